"""docs/report.schema.json: a valid JSON Schema (draft 2020-12) that the report of
operators.report.report_dict meets, with its schema_version; a broken report fails it; every
field it names is described in docs/report.md. Real reports of real runs are checked where
the tests read them (helpers.check_report / read_report)."""
from __future__ import annotations

import copy
import json
import os

import jsonschema
import numpy as np
import pytest

from scan_to_cad.addon.reconstruct import ReconstructSettings
from scan_to_cad.addon.reconstruct.results import Cluster, FittedObject, ReconstructResult
from scan_to_cad.operators import report as report_mod

from helpers import REPO_ROOT, REPORT_SCHEMA, check_report


def _report(nan_rmse: bool = False) -> dict:
    """report_dict of a result with one fitted object and one unidentified cluster, offset scan."""
    from scan_to_cad.operators.jobs import ReconstructJob

    m = np.eye(4)
    m[:3, 3] = (0.5, -0.25, 0.0)
    obj = FittedObject(class_name="Table_2", group="tables", confidence=0.91, params={"upLength": 1.2},
                       matrix=m, position=m[:3, 3].copy(), yaw_deg=12.5,
                       rmse=float("nan") if nan_rmse else 0.008, fitness=0.97, mean_dev=0.006, max_dev=0.07,
                       std_dev=0.007, mean_dev_before_refine=0.009, refined=True, n_points=100,
                       point_indices=np.arange(100), deviations=np.zeros(100, np.float32),
                       network_params={"upLength": 1.3}, model="furniture", network_class="Table_5",
                       classes_tried=[("Table_5", 0.6, 0.02), ("Table_2", 0.3, float("inf"))], fit_share=0.99)
    cl = Cluster(center=np.array([1.0, 2.0, 0.3]), center_levelled=np.zeros(3), size=np.array([0.4, 0.4, 0.6]),
                 n_points=50, point_indices=np.arange(100, 150), touches_floor=False, reason="low confidence")
    res = ReconstructResult(objects=[obj], unidentified=[cl], timings={"total": 1.5}, up_rotation=np.eye(3),
                            up_translation=np.zeros(3), floor_height=0.001, floor_found=True, n_points=400,
                            settings=ReconstructSettings(), messages=["a note"],
                            dropped={"too_few_points": 3, "too_small": 0, "too_large": 0})
    job = ReconstructJob(scan_name="room", points=np.zeros((400, 3)), settings=res.settings, models={},
                         registry=None, result=res, timings={"read": 0.1})
    scan = {"s2c_offset": [500000.25, 5000000.75, 120.5], "s2c_source": "/x/room.ply", "s2c_format": "ply-binary-le"}
    return json.loads(json.dumps(report_mod.report_dict(job, scan), allow_nan=False))


def test_the_schema_is_valid_draft_2020_12():
    schema = json.load(open(REPORT_SCHEMA, encoding="utf-8"))
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["properties"]["schema_version"]["const"] == report_mod.SCHEMA_VERSION
    assert schema["properties"]["format"]["const"] == report_mod.REPORT_FORMAT


def test_report_dict_meets_the_schema():
    rep = check_report(_report())
    assert rep["schema_version"] == report_mod.SCHEMA_VERSION and rep["format"] == "scan_to_cad.report/1"
    assert rep["objects"][0]["position_file"] == [500000.75, 5000000.5, 120.5]
    assert rep["objects"][0]["classes_tried"][1]["icp_score"] is None  # inf -> null
    check_report(_report(nan_rmse=True))  # no inlier: rmse null


BROKEN = {
    "no schema_version": lambda r: r.pop("schema_version"),
    "other schema_version": lambda r: r.update(schema_version=2),
    "other format": lambda r: r.update(format="scan_to_cad.report/0"),
    "unknown top-level field": lambda r: r.update(extra=1),
    "position of 2 values": lambda r: r["objects"][0].update(position=[0.0, 1.0]),
    "parameters as a JSON string": lambda r: r["objects"][0].update(parameters='{"upLength": 1.2}'),
    "confidence above 1": lambda r: r["objects"][0].update(confidence=1.5),
    "unknown fit kind": lambda r: r["objects"][0].update(fit="rough"),
    "object without class": lambda r: r["objects"][0].pop("class"),
    "misspelt object field": lambda r: r["objects"][0].update(mean_devation=0.1),
    "cluster without reason": lambda r: r["unidentified"][0].pop("reason"),
    "negative point count": lambda r: r["scan"].update(n_points=-1),
    "offset as text": lambda r: r["scan"].update(offset="0 0 0"),
    "timing as text": lambda r: r["timings_s"].update(total="1.5"),
    "matrix of 3 rows": lambda r: r["objects"][0].update(matrix_file=r["objects"][0]["matrix_file"][:3]),
}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_a_broken_report_fails_the_schema(name):
    rep = copy.deepcopy(_report())
    BROKEN[name](rep)
    with pytest.raises(jsonschema.ValidationError):
        check_report(rep)


def test_every_field_of_the_schema_is_in_report_md():
    schema = json.load(open(REPORT_SCHEMA, encoding="utf-8"))
    doc = open(os.path.join(REPO_ROOT, "docs", "report.md"), encoding="utf-8").read()
    names = set(schema["properties"]) | set(schema["properties"]["scan"]["properties"])
    names |= set(schema["$defs"]["object"]["properties"]) | set(schema["$defs"]["cluster"]["properties"])
    missing = sorted(n for n in names if f'"{n}"' not in doc and f"`{n}`" not in doc)
    assert not missing, missing
