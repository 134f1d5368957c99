"""Model files refused with one clear message (issue 32): the schema of the metadata, detail,
gate and params files (addon/model_files.py), the model's sha256, the .npz zip bomb, a room's
labels_file outside its folder. Each file is a minimal one the test writes itself."""
import io
import json
import os
import shutil
import tracemalloc
import zipfile
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from scan_to_cad.addon import detail, gate, model_files, rooms
from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.inference import ONNX_DIR, load_model
from scan_to_cad.addon.io_scan import write_ply
from scan_to_cad.addon.registry import load_registry

from helpers import metadata, write_tiny_model

NAMES = [c.name for c in load_registry().subset("furniture")]


@pytest.fixture
def tiny(tmp_path):
    """The tiny real ONNX graph with its metadata (sha256 recorded) -> (onnx path, metadata)."""
    path = str(tmp_path / "tiny.onnx")
    write_tiny_model(path)
    meta = dict(metadata(NAMES), model_sha256=model_files.sha256_of(path))
    write_meta(path, meta)
    return path, meta


def write_meta(path: str, meta) -> None:
    with open(os.path.splitext(path)[0] + ".json", "w", encoding="utf-8") as fh:
        json.dump(meta, fh)


def refused(path: str, pattern: str) -> str:
    with pytest.raises(ScanToCADError, match=pattern) as info:
        load_model(path)
    msg = str(info.value)
    assert "\n" not in msg and path.replace(".onnx", "") in msg  # one line, naming the file
    return msg


# ------------------------------------------------------------------ metadata

@pytest.mark.parametrize("change, pattern", [
    ({"classes": [{}]}, r"classes\[0\] must be a string, got an object"),
    ({"classes": "Chair_1"}, r"classes must be a list"),
    ({"classes": []}, r"classes must have 1 to"),
    ({"param_names": ["p"]}, r"param_names must be an object"),
    ({"param_names": {"Chair_1": "p_seat"}}, r"param_names.Chair_1 must be a list"),
    ({"param_names": {"Chair_1": [1, 2]}}, r"param_names.Chair_1\[0\] must be a string"),
    ({"param_slices": {"Chair_1": [0, "5"]}}, r"param_slices.Chair_1\[1\] must be a whole number"),
    ({"param_slices": {"Chair_1": 5}}, r"param_slices.Chair_1 must be a list"),
    ({"param_slices": {"Chair_1": [0, 5, 6]}}, r"param_slices.Chair_1 must have 2 entries"),
    ({"n_points": "1024"}, r"n_points must be a whole number"),
    ({"n_points": 1.5}, r"n_points must be a whole number"),
    ({"n_points": 10 ** 12}, r"n_points must lie in"),
    ({"n_points": True}, r"n_points must be a whole number, got a boolean"),
    ({"training": {"augment": [1]}}, r"training.augment must be an object"),
    ({"training": {"augment": {"flip": "yes"}}}, r"training.augment.flip must be a number"),
    ({"training": "smanet"}, r"training must be an object"),
    ({"preprocess": {"grid": 100000}}, r"preprocess.grid must lie in"),
    ({"preprocess": {"channels": "occupancy"}}, r"preprocess.channels must be a list"),
    ({"input": "pixels"}, r"input must be one of"),
    ({"registry_fingerprint": 7}, r"registry_fingerprint must be a string"),
    ({"model_sha256": "abc"}, r"model_sha256 is not of the expected form"),
    ({"ranges": {"Chair_1": [[0, float("nan")]]}}, r"ranges.Chair_1\[0\]\[1\] must lie in"),
])
def test_malformed_metadata_names_the_field(tiny, change, pattern):
    path, meta = tiny
    write_meta(path, dict(meta, **change))
    refused(path, "Model metadata file .*tiny.json: " + pattern)


def test_missing_field_and_non_object_metadata(tiny):
    path, meta = tiny
    write_meta(path, {k: v for k, v in meta.items() if k != "param_slices"})
    refused(path, r"param_slices is missing \(the file is incomplete\)")
    write_meta(path, [meta])
    refused(path, "is not a JSON object")


def test_deeply_nested_metadata_refused_without_recursion(tiny):
    """100,000 nested lists: a RecursionError from json before; now refused by depth, unparsed."""
    path, meta = tiny
    text = json.dumps(meta)[:-1] + ', "evaluation": ' + "[" * 100_000 + "]" * 100_000 + "}"
    with open(os.path.splitext(path)[0] + ".json", "w") as fh:
        fh.write(text)
    refused(path, "unreadable: nested 100001 levels deep")
    # Brackets inside strings are not nesting: the same text as a string value loads.
    write_meta(path, dict(meta, note="[" * 100_000))
    assert load_model(path, detail=False).class_names == NAMES


def test_unreadable_metadata_bytes(tiny, monkeypatch):
    path, meta = tiny
    jpath = os.path.splitext(path)[0] + ".json"
    with open(jpath, "wb") as fh:
        fh.write(json.dumps(meta).encode()[:-2] + b'\xff"}')
    refused(path, "unreadable: not UTF-8")
    with open(jpath, "w") as fh:
        fh.write('{"n_points": ' + "9" * 5000 + "}")  # int() of 5000 digits: ValueError in json
    refused(path, "unreadable")
    write_meta(path, meta)
    monkeypatch.setattr(model_files, "MAX_JSON_BYTES", 1000)
    refused(path, "bytes, over the 1000 bytes a model file may have")


# ------------------------------------------------------------------ integrity

def test_another_onnx_beside_the_metadata_is_refused(tiny, tmp_path):
    path, meta = tiny
    assert load_model(path).class_names == NAMES  # its own metadata: accepted
    other = str(tmp_path / "other.onnx")
    shutil.copyfile(path, other)
    with open(other, "ab") as fh:  # another file: the sha256 is checked before onnxruntime reads it
        fh.write(b"\x00")
    write_meta(other, meta)
    msg = refused(other, "is not the network its metadata .*other.json describes")
    assert meta["model_sha256"][:12] in msg
    # Without a recorded sha256 (a model exported before issue 32) the metadata's other checks decide.
    write_meta(path, {k: v for k, v in meta.items() if k != "model_sha256"})
    assert load_model(path).class_names == NAMES


def test_shipped_metadata_beside_another_network_is_refused(tmp_path):
    src = os.path.join(ONNX_DIR, "furniture.json")
    if not os.path.exists(src):
        pytest.skip("no shipped model")
    meta = json.load(open(src, encoding="utf-8"))
    assert meta["model_sha256"] == model_files.sha256_of(os.path.join(ONNX_DIR, "furniture.onnx"))
    path = str(tmp_path / "furniture.onnx")
    write_tiny_model(path)  # same outputs (10 classes, 56 parameters): only the sha256 tells them apart
    shutil.copyfile(src, str(tmp_path / "furniture.json"))
    refused(path, "is not the network its metadata")


def test_a_model_and_its_stages_are_hashed_once(monkeypatch, tmp_path):
    """load_model with the pair stage, the parameter stage and the gate: one hash of the .onnx."""
    if not os.path.exists(os.path.join(ONNX_DIR, "furniture.params.npz")):
        pytest.skip("no shipped stages")
    for ext in (".onnx", ".json", ".detail.json", ".params.npz", ".gate.json"):
        shutil.copyfile(os.path.join(ONNX_DIR, "furniture" + ext), str(tmp_path / ("furniture" + ext)))
    calls = []
    real = model_files.sha256_of
    monkeypatch.setattr(model_files, "sha256_of", lambda p: calls.append(p) or real(p))
    model_files._file_sha256.cache_clear()
    path = str(tmp_path / "furniture.onnx")
    model = load_model(path)
    assert gate.load_gate(path) is not None and model.detail is not None and model.params_stage is not None
    assert calls == [os.path.abspath(path)]


# ------------------------------------------------------------------ detail and gate

def stump(f=0) -> dict:
    return {"feature": [f, 0, 0], "threshold": [0.5, 0, 0], "missing_left": [1, 0, 0], "left": [1, 0, 0],
            "right": [2, 0, 0], "is_leaf": [0, 1, 1], "value": [0.0, -1.0, 1.0]}


def detail_file(model_path: str) -> dict:
    return {"format": detail.FORMAT, "model_sha256": detail.model_sha256(model_path),
            "stages": [{"pair": ["Table_1", "Table_5"], "features": list(detail.FEATURE_NAMES),
                        "baseline": 0.0, "trees": [stump()]}]}


def gate_file(model_path: str) -> dict:
    return {"format": gate.FORMAT, "model_sha256": detail.model_sha256(model_path),
            "features": list(gate.FEATURE_NAMES), "baseline": 0.1, "trees": [stump()], "threshold": 0.5,
            "group": {"baseline": 0.0, "trees": [stump(1)]}}


def write_json(path, obj) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(obj, fh)


def set_in(obj: dict, keys: tuple, value) -> dict:
    out = json.loads(json.dumps(obj))
    node = out
    for k in keys[:-1]:
        node = node[k]
    node[keys[-1]] = value
    return out


@pytest.mark.parametrize("keys, value, pattern", [
    (("stages", 0, "trees", 0, "feature", 1), "x", r"stages\[0\]\.trees\[0\]\.feature must be a list of whole "
                                                   r"numbers, one entry is the string 'x'"),
    (("stages", 0, "trees", 0, "threshold", 0), [0.5], r"stages\[0\]\.trees\[0\]\.threshold must be a list of numbers, "
                                                      r"one entry is a list"),
    (("stages", 0, "trees", 0, "value"), [0.0, 1.0], r"stages\[0\]\.trees\[0\] has node lists of different lengths"),
    (("stages", 0, "trees", 0, "is_leaf", 0), 2, r"stages\[0\]\.trees\[0\]\.is_leaf must hold only 0 / 1"),
    (("stages", 0, "trees", 0), [], r"stages\[0\]\.trees\[0\] must be an object"),
    (("stages", 0, "baseline"), "0.0", r"stages\[0\]\.baseline must be a number"),
    (("stages", 0, "pair"), ["Table_1", "Table_5", "Table_2"], r"stages\[0\]\.pair must have 2 entries"),
    (("stages", 0, "features"), "top_length", r"stages\[0\]\.features must be a list"),
    (("stages", 0, "uses_logit_difference"), "no", r"stages\[0\]\.uses_logit_difference must be true or false"),
    (("stages",), {}, r"stages must be a list"),
    (("model_sha256",), 5, r"model_sha256 must be a string"),
])
def test_malformed_detail_file_names_the_field(tiny, keys, value, pattern):
    path, _ = tiny
    good = detail_file(path)
    write_json(detail.detail_path(path), good)
    assert load_model(path).detail.pairs == [("Table_1", "Table_5")]
    write_json(detail.detail_path(path), set_in(good, keys, value))
    refused(path, r"Detail-stage file .*tiny.detail.json: " + pattern)


def test_detail_trees_beyond_their_inputs_or_too_large_refused(tiny):
    path, _ = tiny
    good = detail_file(path)
    write_json(detail.detail_path(path), set_in(good, ("stages", 0, "trees", 0, "feature", 0), 10 ** 6))
    refused(path, "does not fit the model: its trees read feature 1000000 of 33 inputs")
    huge = set_in(good, ("stages", 0, "trees"), [stump()] * 1000 + [{k: [0] * 3000 for k in stump()}])
    write_json(detail.detail_path(path), huge)
    refused(path, r"stages\[0\]\.trees has 1001 trees of up to 3000 nodes")
    deep = {k: [0] * 200 for k in stump()}  # a chain: node i -> i + 1, the last a leaf
    deep.update(left=list(range(1, 201)), right=list(range(1, 201)), is_leaf=[0] * 199 + [1])
    deep["left"][-1] = deep["right"][-1] = 0
    write_json(detail.detail_path(path), set_in(good, ("stages", 0, "trees"), [deep]))
    refused(path, "deeper than 64 levels")


@pytest.mark.parametrize("keys, value, pattern", [
    (("threshold",), "0.5", r"threshold must be a number"),
    (("threshold",), 7, r"threshold must lie in \[0.0, 1.0\]"),
    (("group",), [1], r"group must be an object"),
    (("group", "trees", 0, "left"), None, r"group\.trees\[0\]\.left must be a list"),
    (("trees",), [stump(10 ** 5)], r"is malformed: its trees read feature 100000 of"),
    (("baseline",), float("inf"), r"baseline must lie in"),
])
def test_malformed_gate_file_names_the_field(tiny, keys, value, pattern):
    path, _ = tiny
    good = gate_file(path)
    write_json(gate.gate_path(path), good)
    assert gate.load_gate(path).group_trees is not None
    write_json(gate.gate_path(path), set_in(good, keys, value))
    with pytest.raises(ScanToCADError, match=r"Furniture-gate file .*tiny.gate.json.* " + pattern):
        gate.load_gate(path)


# ------------------------------------------------------------------ params npz

def params_arrays(k: int = 2) -> dict:
    T, n = 2, 3
    return {"Table_1/feature": np.zeros((T, n), np.int16), "Table_1/threshold": np.zeros((T, n)),
            "Table_1/missing_left": np.zeros((T, n), bool), "Table_1/left": np.zeros((T, n), np.int16),
            "Table_1/right": np.zeros((T, n), np.int16), "Table_1/is_leaf": np.ones((T, n), bool),
            "Table_1/value": np.zeros((T, n)), "Table_1/output": np.array([0, 1], np.int16),
            "Table_1/baseline": np.zeros(k)}


def params_meta(model_path: str) -> dict:
    return {"format": detail.PARAMS_FORMAT, "model_sha256": detail.model_sha256(model_path),
            "features": list(detail.MEASURED_NAMES), "classes": {"Table_1": 8}}


def write_params(model_path: str, meta, arrays: dict) -> str:
    out = detail.params_path(model_path)
    np.savez(out, meta=np.array(json.dumps(meta)), **arrays)
    return out


def test_params_file_loads_and_malformed_meta_refused(tiny):
    path, _ = tiny
    arrays = params_arrays(8)
    write_params(path, params_meta(path), arrays)
    assert load_model(path).params_stage is not None
    write_params(path, dict(params_meta(path), classes={"Table_1": "8"}), arrays)
    refused(path, r"Parameter-stage file .*: classes\.Table_1 must be a whole number")
    write_params(path, dict(params_meta(path), classes=["Table_1"]), arrays)
    refused(path, r"classes must be an object")
    np.savez(detail.params_path(path), meta=np.array([1, 2]), **arrays)
    refused(path, r"meta must be one JSON string")
    write_params(path, params_meta(path), dict(arrays, **{"Table_1/left": np.zeros(3, np.int16)}))
    refused(path, r"array Table_1/left must be 2-D")
    write_params(path, params_meta(path), dict(arrays, **{"Table_1/value": np.full((2, 3), np.nan)}))
    refused(path, r"array Table_1/value holds a number that is not finite")


def test_params_npz_with_pickled_objects_refused(tiny):
    path, _ = tiny
    out = detail.params_path(path)
    np.savez(out, meta=np.array(json.dumps(params_meta(path))), evil=np.array([{"a": 1}], dtype=object),
             **params_arrays(8))
    refused(path, r"array 'evil.npy' has dtype object")
    with zipfile.ZipFile(out, "w") as z:
        z.writestr("readme.txt", b"hello")
    refused(path, r"member 'readme.txt' is not an .npy array")


def zip_bomb(path: str, values: int) -> None:
    """An .npz with one float64 array of `values` zeros, deflated (level 1: quick, still 200 times smaller)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z, \
            z.open("Table_1/value.npy", "w", force_zip64=True) as fh:
        np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (values,)})
        block = bytes(2 ** 22)
        for _ in range(values * 8 // len(block)):
            fh.write(block)


def test_npz_zip_bomb_is_refused_from_its_header(tiny):
    """A 1.2 MB .params.npz holding 256 MB of zeros: refused from the .npy header, with well
    under 10 MB allocated (np.load expanded such an array whole before the owner check)."""
    path, _ = tiny
    out = detail.params_path(path)
    zip_bomb(out, 2 ** 25)
    assert os.path.getsize(out) < 2 * 2 ** 20
    tracemalloc.start()
    try:
        with pytest.raises(ScanToCADError, match=r"array 'Table_1/value.npy' of shape \(33554432,\) \(float64\) "
                                                 r"takes the file's arrays over 128 MB; it is not a model file"):
            detail.load_params_stage(path, NAMES, [(0, 5)] * len(NAMES))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 10 * 2 ** 20


def test_truncated_and_corrupt_npz(tiny):
    path, _ = tiny
    out = write_params(path, params_meta(path), params_arrays(8))
    data = open(out, "rb").read()
    with open(out, "wb") as fh:
        fh.write(data[: len(data) // 2])
    refused(path, "Parameter-stage file .* is unreadable")
    flipped = bytearray(data)
    flipped[200] ^= 0xFF  # inside the first member's (stored) header or data
    with open(out, "wb") as fh:
        fh.write(bytes(flipped))
    with pytest.raises(ScanToCADError, match="Parameter-stage file"):
        load_model(path)


# ------------------------------------------------------------------ rooms

def room_files(folder, labels_file) -> str:
    os.makedirs(folder, exist_ok=True)
    pts = np.random.default_rng(0).uniform(-1, 1, (20, 3))
    write_ply(os.path.join(folder, "r.ply"), pts, np.full((20, 3), 0.5))
    np.save(os.path.join(folder, "r.labels.npy"), np.zeros(20, np.int32))
    js = os.path.join(folder, "r.json")
    write_json(js, {"format": rooms.FORMAT, "seed": 1, "classes": [], "n_points": 20, "instances": [],
                    "labels_file": labels_file})
    return js


def test_room_labels_file_outside_its_folder_refused(tmp_path):
    outside = tmp_path / "secret.labels.npy"
    np.save(outside, np.zeros(20, np.int32))
    room = tmp_path / "room"
    assert len(rooms.load_room(room_files(room, "r.labels.npy")).labels) == 20
    for name in ("../secret.labels.npy", str(outside), "sub/../../secret.labels.npy"):
        with pytest.raises(ScanToCADError, match="outside the room's folder"):
            rooms.load_room(room_files(room, name))
    os.symlink(outside, room / "link.labels.npy")  # a link inside that points out
    with pytest.raises(ScanToCADError, match="outside the room's folder"):
        rooms.load_room(room_files(room, "link.labels.npy"))
    for bad in (None, 5, "", "."):
        with pytest.raises(ScanToCADError, match="labels_file"):
            rooms.load_room(room_files(room, bad))


# ------------------------------------------------------------------ property-based

JSON_VALUES = st.recursive(st.none() | st.booleans() | st.integers(-2 ** 70, 2 ** 70) | st.floats()
                           | st.text(max_size=8), lambda c: st.lists(c, max_size=3)
                           | st.dictionaries(st.text(max_size=6), c, max_size=3), max_leaves=8)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_any_field_any_value_is_loaded_or_refused(tiny, data):
    """One field of the metadata, the detail file or the gate file replaced by any JSON value
    (at any depth): the model loads, or one ScanToCADError; nothing else escapes."""
    path, meta = tiny
    which = data.draw(st.sampled_from(["metadata", "detail", "gate"]))
    doc = {"metadata": meta, "detail": detail_file(path), "gate": gate_file(path)}[which]
    keys, node = [], doc
    while isinstance(node, (dict, list)) and node and data.draw(st.booleans()):
        k = data.draw(st.sampled_from(sorted(node)) if isinstance(node, dict) else st.integers(0, len(node) - 1))
        keys.append(k)
        node = node[k]
    value = data.draw(JSON_VALUES)
    bad = set_in(doc, tuple(keys), value) if keys else value
    target = {"metadata": os.path.splitext(path)[0] + ".json", "detail": detail.detail_path(path),
              "gate": gate.gate_path(path)}[which]
    for p in (detail.detail_path(path), gate.gate_path(path)):
        if os.path.exists(p):
            os.remove(p)
    write_json(target, bad)
    try:
        load_model(path)
        gate.load_gate(path)
    except ScanToCADError as exc:
        assert str(exc) and "\n" not in str(exc)
    finally:
        write_meta(path, meta)


# ------------------------------------------------------------------ the fuzz script

def test_fuzz_models_mutations_are_seeded_and_bounded():
    """tools/fuzz_models.py: the same seed gives the same mutated files, the document is left alone."""
    import argparse
    import random

    from scan_to_cad.tools import fuzz_models

    doc = {"classes": ["Chair_1"], "trees": [stump(), stump(1)], "n": 3}
    fields = fuzz_models._paths(doc)
    first = [fuzz_models.dump_json(fuzz_models.mutate_json_doc(random.Random(s), doc, fields)[0]) for s in range(30)]
    again = [fuzz_models.dump_json(fuzz_models.mutate_json_doc(random.Random(s), doc, fields)[0]) for s in range(30)]
    assert first == again and len(set(first)) > 10
    assert doc["trees"][0] == stump()  # the document itself is left alone
    raw = json.dumps(doc).encode()
    assert {fuzz_models.mutate_bytes(random.Random(s), raw, [raw])[0] for s in range(20)} - {raw}


@pytest.mark.slow
def test_fuzz_models_short_run_has_no_bad_outcome():
    import argparse

    from scan_to_cad.tools import fuzz_models

    if not os.path.exists(os.path.join(ONNX_DIR, "furniture.params.npz")):
        pytest.skip("no shipped stages")
    args = argparse.Namespace(cases=3, seed=5, timeout=120.0, mem_mb=1024, root=fuzz_models.REPO, progress=0)
    rep = fuzz_models.run(args)
    assert sum(rep["counts"].values()) == 3 and set(rep["counts"]) <= {"ok", "refused"}, rep["signatures"]
