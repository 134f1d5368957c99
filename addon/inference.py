"""onnxruntime wrapper for the shipped models, with the metadata check (numpy + onnxruntime only).

A model is `onnx/<name>.onnx` plus `onnx/<name>.json` (docs/DESIGN.md "Models").
`load_model` refuses a model whose metadata does not match the registry the
add-on runs with, so a parameter is never read into the wrong slot.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

from . import model_files
from .detail import DetailStages, ParamStage, load_detail, load_params_stage, measure
from .errors import ScanToCADError
from .preprocess import preprocess_points, preprocess_variants, resolve_settings, stack_prepared
from .registry import PACKAGE_ROOT, Registry, TemplateClass, load_registry

ONNX_DIR = os.path.join(PACKAGE_ROOT, "onnx")
#: Rows per onnxruntime call (Model.run): bounds the peak memory of a batch (docs/tuning.md).
RUN_CHUNK = 32


@dataclass
class Prediction:
    """One cluster's result. params: (k,) float64 raw units (m / deg), clipped to the ranges."""
    class_name: str
    group: str
    confidence: float
    probabilities: np.ndarray
    params: np.ndarray
    params_dict: dict
    # Every class's estimate from the same network output, {class: (k,) raw units}:
    # the reconstruction tries the runner-up classes' own parameters when it verifies
    # the identification geometrically.
    all_params: dict | None = None


class Outputs(NamedTuple):
    """One batched pass: network logits (B, n_classes); class probabilities (B, n_classes)
    float64 after the pair stage; normalised params (B, P_total) after the parameter stage
    (each cloud's identified class only); the network's own normalised params."""
    logits: np.ndarray
    probs: np.ndarray
    params: np.ndarray
    network_params: np.ndarray


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def _group_means(rows: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """The means of consecutive groups of rows, counts[i] rows in group i (every count >= 1)."""
    if len(rows) == len(counts):
        return rows
    if (counts == counts[0]).all():
        return rows.reshape(len(counts), int(counts[0]), -1).mean(axis=1)
    ends = np.cumsum(counts)
    return np.concatenate([rows[e - c:e].reshape(1, c, -1).mean(axis=1) for c, e in zip(counts, ends)])


def resolve_model_path(name_or_path: str) -> str:
    """"furniture" / "robot" -> <package>/onnx/<name>.onnx; a path is returned as is."""
    if os.sep in name_or_path or name_or_path.endswith(".onnx"):
        return os.path.abspath(name_or_path)
    return os.path.join(ONNX_DIR, f"{name_or_path}.onnx")


def check_metadata(meta: dict, registry: Registry, source: str) -> list[TemplateClass]:
    """Raise ScanToCADError unless `meta` describes exactly the registry's classes,
    parameter order and ranges; returns those classes in model order."""
    try:
        classes = list(meta["classes"])
        slices = meta["param_slices"]
        names = meta["param_names"]
        fingerprint = meta["registry_fingerprint"]
    except (KeyError, TypeError) as exc:
        raise ScanToCADError(f"Model metadata {source} is incomplete (missing {exc}); re-export the model") from None
    unknown = [c for c in classes if c not in registry.by_name]
    if unknown:
        raise ScanToCADError(f"Model {source} was trained on classes {unknown} that the template "
                             f"registry does not have; it does not match this add-on version")
    out = [registry.by_name[c] for c in classes]
    start = 0
    for c in out:
        if list(names.get(c.name, [])) != c.param_names:
            raise ScanToCADError(f"Model {source}: {c.name} parameters {names.get(c.name)} differ from the "
                                 f"registry's {c.param_names}; the model must be retrained or re-exported")
        if list(slices.get(c.name, [])) != [start, start + len(c.params)]:
            raise ScanToCADError(f"Model {source}: the parameter layout of {c.name} is inconsistent")
        start += len(c.params)
    if fingerprint != registry.fingerprint(classes):
        raise ScanToCADError(f"Model {source} was trained with a different template registry (parameter "
                             f"ranges or classes changed); it does not match this add-on version")
    return out


def check_integrity(path: str, meta: dict, source: str) -> None:
    """Raise ScanToCADError unless the .onnx file is the one its metadata describes: its
    size within model_files.MAX_ONNX_BYTES and, where the metadata records it (every
    export since issue 32), its sha256 (hashed once per file version)."""
    size = os.path.getsize(path)
    if size > model_files.MAX_ONNX_BYTES:
        raise ScanToCADError(f"Model file {path} is {size} bytes, over the {model_files.MAX_ONNX_BYTES // 2 ** 20} MB "
                             f"a model may have")
    want = meta.get("model_sha256")
    if want is None:
        return
    got = model_files.file_sha256(path)
    if got != want:
        raise ScanToCADError(f"Model file {path} is not the network its metadata {source} describes (sha256 "
                             f"{(got or 'unreadable')[:12]}..., the metadata records {want[:12]}...); put the "
                             f"matching .onnx and .json together or re-export the model")


class Model:
    """A loaded model. `predict` runs ONE batched onnxruntime call for all clouds."""

    def __init__(self, path: str, meta: dict, classes: list[TemplateClass], session,
                 detail: DetailStages | None = None, params_stage: ParamStage | None = None):
        self.path, self.meta, self.classes, self.session = path, meta, classes, session
        self.detail = detail  # addon/detail.py: splits each confused pair by measured details
        self.params_stage = params_stage  # addon/detail.py: corrects the parameters by measured details
        self.settings = resolve_settings(meta.get("preprocess"))
        self.input = meta.get("input", "voxels")
        self.n_points = int(meta.get("n_points", 1024))
        self.slices = [tuple(meta["param_slices"][c.name]) for c in classes]
        self.lows = np.concatenate([c.lows for c in classes])
        self.highs = np.concatenate([c.highs for c in classes])
        # Test-time variants (preprocess.preprocess_variants): mirrored only where the model
        # was trained on mirrored clouds (the furniture model; not the robot, whose arm is not
        # mirror symmetric). `variants` is what a call without its own count uses.
        augment = (meta.get("training") or {}).get("augment") or {}
        self.mirror = float(augment.get("flip", 0.0)) > 0.0
        self.variants = 1

    @property
    def class_names(self) -> list[str]:
        return [c.name for c in self.classes]

    def inputs(self, clouds: Sequence[np.ndarray]) -> dict:
        """The network inputs for these clouds (preprocessing only, no variants)."""
        return self._prepare(clouds, 1)[0]

    def _variants(self, variants: int | None) -> int:
        n = self.variants if variants is None else variants
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ScanToCADError(f"The number of test-time variants must be a whole number >= 1, got {n!r}")
        return int(n)

    def _prepare(self, clouds: Sequence[np.ndarray], variants: int, subsets: bool = False
                 ) -> tuple[dict, list | None, np.ndarray]:
        """(network inputs, per cloud the cleaned canonical clouds the detail stages measure
        or None for a point model, each cloud's number of input rows). A voxel model gets
        up to `variants` rows per cloud, cloud by cloud (preprocess.preprocess_variants:
        the cloud and its copies, or with `subsets` its disjoint subsets where it is large
        enough; a cloud too small for `variants` subsets gives fewer)."""
        if self.input == "points":
            if variants != 1:
                raise ScanToCADError(f"The point-based model {self.path} has no test-time variants")
            outs = [preprocess_points(c, self.n_points, self.settings) for c in clouds]
            return ({"points": np.stack([o[0] for o in outs]), "size": np.stack([o[1] for o in outs])}, None,
                    np.ones(len(clouds), dtype=np.int64))
        if len(clouds) == 0:
            raise ScanToCADError("No point clouds to preprocess")
        preps = [preprocess_variants(c, variants, self.settings, self.mirror, subsets) for c in clouds]
        voxels, size = stack_prepared([p for ps in preps for p in ps])
        return ({"voxels": voxels, "size": size}, [[p.local for p in ps if p.variant != "copy"] for ps in preps],
                np.array([len(ps) for ps in preps], dtype=np.int64))

    def run(self, feeds: dict) -> tuple[np.ndarray, np.ndarray]:
        """Raw outputs: logits (B, n_classes), params (B, P_total) normalised. The session
        runs on at most RUN_CHUNK rows at a time, so memory stays bounded however many
        clusters (and variants of them) a scene has."""
        n = len(next(iter(feeds.values())))
        out = []
        try:
            for a in range(0, max(n, 1), RUN_CHUNK):
                out.append(self.session.run(["logits", "params"], {k: v[a:a + RUN_CHUNK] for k, v in feeds.items()}))
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ScanToCADError(f"The model {self.path} failed to run: {exc}") from exc
        if len(out) == 1:
            return out[0][0], out[0][1]
        return np.concatenate([o[0] for o in out]), np.concatenate([o[1] for o in out])

    def _network(self, clouds: Sequence[np.ndarray], variants: int | None, subsets: bool = False
                 ) -> tuple[np.ndarray, np.ndarray, list | None]:
        """`network`, with per cloud every cleaned canonical cloud the detail stages measure."""
        n = self._variants(variants)
        feeds, measured_clouds, counts = self._prepare(clouds, n, bool(subsets))
        logits, net_params = self.run(feeds)
        return _group_means(logits, counts), _group_means(net_params, counts), measured_clouds

    def network(self, clouds: Sequence[np.ndarray], variants: int | None = None, subsets: bool = False
                ) -> tuple[np.ndarray, np.ndarray, list | None]:
        """The network alone: (logits (B, C), normalised params (B, P_total), each cloud's
        cleaned canonical points, or its first subset (below), or None for a point model);
        with `variants` n > 1 the logits and params are the means over the cloud's n rows:
        the cloud and its n - 1 copies, or with `subsets`, for a cloud of at least 2 x
        preprocess.SUBSET_POINTS points, up to n disjoint subsets of it."""
        logits, net_params, measured_clouds = self._network(clouds, variants, subsets)
        return logits, net_params, None if measured_clouds is None else [ls[0] for ls in measured_clouds]

    def outputs(self, clouds: Sequence[np.ndarray], variants: int | None = None,
                subsets: bool = False) -> Outputs:
        """The network, then the model's detail stages where it has them: the pair stage
        splits a confused pair's probability, the parameter stage corrects the estimate
        of each cloud's identified class. The points are measured once for both.

        variants (default: self.variants): with n > 1 the network also sees test-time
        variants of each cloud (preprocess.preprocess_variants) in the same batched call,
        and its logits and parameters are the means over them. The variants are n - 1
        copies of the cloud (mirrored where the model allows it, subsets with jitter), and
        the detail stages read the cloud itself with those means. With `subsets`, a cloud
        of at least 2 x preprocess.SUBSET_POINTS points has up to n disjoint subsets
        instead; the detail stages read each subset with the means, and the pair stage's
        probabilities and the parameter stage's corrections are the means over the
        subsets (the class being the argmax of the mean probabilities). network_params
        are the network's means."""
        logits, net_params, measured_clouds = self._network(clouds, variants, subsets)
        probs = _softmax(logits.astype(np.float64))
        params = net_params
        if measured_clouds is not None:
            need = self.params_stage is not None or (self.detail is not None and self.detail.needs_measure)
            counts = np.array([len(ls) for ls in measured_clouds], dtype=np.int64)
            owner = np.repeat(np.arange(len(clouds)), counts)  # each measured cloud's row
            flat = [p for ls in measured_clouds for p in ls]
            measured = [measure(p) for p in flat] if need else None
            if self.detail is not None:
                probs = _group_means(self.detail.apply(flat, logits[owner], probs[owner], measured), counts)
            if self.params_stage is not None:
                params = _group_means(self.params_stage.apply(measured, logits[owner], net_params[owner],
                                                              probs.argmax(1)[owner]), counts)
        return Outputs(logits, probs, params, net_params)

    def classify(self, clouds: Sequence[np.ndarray], variants: int | None = None,
                 subsets: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Class probabilities (B, n_classes) float64 and normalised params (B, P_total)."""
        out = self.outputs(clouds, variants, subsets)
        return out.probs, out.params

    def predict(self, clouds: Sequence[np.ndarray], variants: int | None = None,
                subsets: bool = False) -> list[Prediction]:
        """clouds: list of (N_i, 3) levelled point arrays in metres -> one Prediction each.
        variants: test-time variants per cloud (`outputs`; default self.variants); subsets:
        a large cloud's variants are disjoint subsets of it (`outputs`)."""
        if len(clouds) == 0:
            return []
        probs, params = self.classify(clouds, variants, subsets)
        raw = self.lows + np.clip(params.astype(np.float64), 0.0, 1.0) * (self.highs - self.lows)
        out = []
        for b in range(len(clouds)):
            ci = int(probs[b].argmax())
            c = self.classes[ci]
            every = {k.name: np.clip(raw[b, a:e], k.lows, k.highs) for k, (a, e) in zip(self.classes, self.slices)}
            vec = every[c.name]
            out.append(Prediction(c.name, c.group, float(probs[b, ci]), probs[b].copy(), vec,
                                  c.as_dict(vec), every))
        return out


def load_model(name_or_path: str, registry: Registry | None = None, threads: int = 2,
               detail: bool = True, variants: int = 1) -> Model:
    """Load a model by name ("furniture", "robot") or .onnx path and check its
    metadata (<same path>.json) against the registry; with `detail`, its detail
    stages too, where it has them (<same path>.detail.json: the pair stage;
    <same path>.params.npz: the parameter stage). variants: the test-time variants a
    predict call uses by default (Model.outputs). Raises ScanToCADError for a
    missing, corrupt or mismatched model or stage."""
    import onnxruntime as ort

    path = resolve_model_path(name_or_path)
    meta_path = os.path.splitext(path)[0] + ".json"
    if not os.path.isfile(path):
        raise ScanToCADError(f"Model file not found: {path}")
    if not os.path.isfile(meta_path):
        raise ScanToCADError(f"Model metadata not found: {meta_path} (it must sit beside the .onnx file)")
    meta = model_files.read_json(meta_path, "Model metadata")
    model_files.check_metadata_file(meta, meta_path)
    classes = check_metadata(meta, registry or load_registry(), meta_path)
    check_integrity(path, meta, meta_path)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    # No busy-waiting between calls: spinning threads take a core from the numpy work that
    # follows each run (docs/tuning.md).
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        session = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime's own error types (InvalidProtobuf, Fail, ...)
        raise ScanToCADError(f"Model file {path} is corrupt or not an ONNX model: {exc}") from exc
    names_in = [i.name for i in session.get_inputs()]
    names_out = [o.name for o in session.get_outputs()]
    expected_in = ["points" if meta.get("input") == "points" else "voxels", "size"]
    if names_in != expected_in or names_out != ["logits", "params"]:
        raise ScanToCADError(f"Model {path} has inputs {names_in} / outputs {names_out}; expected "
                             f"{expected_in} / ['logits', 'params']")
    p_total = sum(len(c.params) for c in classes)
    out_shapes = {o.name: o.shape for o in session.get_outputs()}
    if out_shapes["logits"][-1] != len(classes) or out_shapes["params"][-1] != p_total:
        raise ScanToCADError(f"Model {path} outputs {out_shapes} do not match its metadata "
                             f"({len(classes)} classes, {p_total} parameters)")
    model = Model(path, meta, classes, session)
    model.variants = model._variants(variants)
    if detail:
        model.detail = load_detail(path, model.class_names)
        model.params_stage = load_params_stage(path, model.class_names, model.slices)
    return model
