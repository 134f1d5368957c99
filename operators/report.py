"""The JSON report of a reconstruction (docs/report.md; JSON Schema docs/report.schema.json):
the core's report, the scan it came from and the Blender objects it made; strict JSON (no inf/NaN)."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .jobs import ReconstructJob

REPORT_FORMAT = "scan_to_cad.report/1"
SCHEMA_VERSION = 1  # docs/report.schema.json; raised by a change that breaks readers


def report_dict(job: ReconstructJob, obj=None) -> dict:
    """The batch report (schema in docs/report.md): the core's report plus the scan."""
    rep = job.result.to_report_dict()
    offset = [0.0, 0.0, 0.0]
    scan = {"name": job.scan_name, "n_points": int(len(job.points))}
    if obj is not None:
        offset = [float(v) for v in obj.get("s2c_offset", offset)]
        scan["path"] = obj.get("s2c_source", "")
        scan["format"] = obj.get("s2c_format", "")
    scan["offset"] = offset
    for o, fo in zip(rep["objects"], job.result.objects):
        o["position_file"] = [round(float(a + b), 5) for a, b in zip(fo.position, offset)]
        m = np.array(fo.matrix, dtype=np.float64)
        m[:3, 3] += offset
        o["matrix_file"] = np.round(m, 6).tolist()
    for c, cl in zip(rep["unidentified"], job.result.unidentified):
        c["center_file"] = [round(float(a + b), 5) for a, b in zip(cl.center, offset)]
    for i, o in enumerate(job.objects or []):
        if i < len(rep["objects"]):
            rep["objects"][i]["blender_object"] = o.name
    rep["timings_s"].update({f"blender_{k}": round(v, 4) for k, v in job.timings.items()})
    return _json_safe({"format": REPORT_FORMAT, "schema_version": SCHEMA_VERSION, "scan": scan,
                       "collection": job.collection.name if job.collection is not None else f"{job.scan_name} CAD",
                       **rep})


def _json_safe(x):
    """Replace inf/NaN by None all through a report (strict JSON)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x
