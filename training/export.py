"""Export a checkpoint to ONNX + metadata JSON, and check torch and onnxruntime agree.

    python -m training.export --ckpt runs/NAME/best.pt --out onnx/furniture.onnx
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import torch

from scan_to_cad.addon.model_files import sha256_of
from scan_to_cad.addon.preprocess import resolve_settings
from scan_to_cad.addon.registry import load_registry

from .data import layout_for, make_inputs
from .train import build_model, load_checkpoint

TOLERANCE = 1e-4


def metadata_for(ckpt: dict) -> dict:
    """The metadata JSON contents for a checkpoint (see docs/DESIGN.md "Models")."""
    config = ckpt["config"]
    reg = load_registry()
    layout = layout_for(config["which"], reg)
    return {
        "format": 1,
        "model": config["which"],
        "architecture": config["kind"],
        "input": "voxels" if config["kind"] == "smanet" else "points",
        "n_points": config["hparams"]["n_points"],
        "classes": layout.names,
        "groups": {c.name: c.group for c in layout.classes},
        "param_slices": {n: list(s) for n, s in zip(layout.names, layout.slices)},
        "param_names": {c.name: c.param_names for c in layout.classes},
        "ranges": {c.name: [[p.min, p.max] for p in c.params] for c in layout.classes},
        "units": {c.name: [p.unit for p in c.params] for c in layout.classes},
        "preprocess": resolve_settings(config["preprocess"]),  # every setting inference will use
        "registry_version": reg.version,
        "registry_fingerprint": reg.fingerprint(layout.names),
        "training": {k: v for k, v in config.items() if k not in ("classes", "param_slices")}
        | {"epochs_done": ckpt["epoch"], "elapsed_min": ckpt["elapsed_s"] / 60,
           "history": ckpt.get("history", []), "val_metrics": ckpt.get("val_metrics")},
        "evaluation": None,
    }


def with_sha256(meta: dict, sha256: str) -> dict:
    """The metadata with the .onnx file's sha256 after "model" (load_model refuses another network)."""
    out = {}
    for k, v in meta.items():
        out[k] = v
        if k == "model":
            out["model_sha256"] = sha256
    return out


def example_inputs(config: dict, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random box-and-slab clouds run through the real preprocessing."""
    rng = np.random.default_rng(seed)
    clouds = []
    for _ in range(n):
        dims = rng.uniform(0.3, 1.5, 3)
        pts = rng.uniform(-0.5, 0.5, (int(rng.integers(300, 3000)), 3)) * dims + [0, 0, dims[2] / 2]
        clouds.append(pts)
    return make_inputs(clouds, config["kind"], config["preprocess"], config["hparams"]["n_points"])


def export(ckpt_path: str, out_path: str) -> dict:
    """Write out_path (.onnx) and its .json; returns the metadata. Raises
    RuntimeError if onnxruntime and torch disagree by more than TOLERANCE."""
    import onnxruntime as ort

    ckpt = load_checkpoint(ckpt_path)
    config = ckpt["config"]
    model = build_model(config)
    model.load_state_dict(ckpt["model"])
    model.eval()
    x, s = example_inputs(config, 4)
    in_name = "voxels" if config["kind"] == "smanet" else "points"
    os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
    with torch.no_grad():
        torch.onnx.export(model, (torch.from_numpy(x), torch.from_numpy(s)), out_path,
                          input_names=[in_name, "size"], output_names=["logits", "params"],
                          dynamic_axes={in_name: {0: "batch"}, "size": {0: "batch"},
                                        "logits": {0: "batch"}, "params": {0: "batch"}},
                          opset_version=17, dynamo=False)
    x, s = example_inputs(config, 16, seed=1)
    with torch.no_grad():
        t_logits, t_params = (t.numpy() for t in model(torch.from_numpy(x), torch.from_numpy(s)))
    sess = ort.InferenceSession(out_path, providers=["CPUExecutionProvider"])
    o_logits, o_params = sess.run(["logits", "params"], {in_name: x, "size": s})
    diff = float(max(np.abs(t_logits - o_logits).max(), np.abs(t_params - o_params).max()))
    if diff > TOLERANCE:
        raise RuntimeError(f"onnxruntime and torch disagree by {diff:.2e} (> {TOLERANCE})")
    meta = with_sha256(metadata_for(ckpt), sha256_of(out_path))
    meta["export_check"] = {"max_abs_diff": diff, "n": len(x)}
    json_path = os.path.splitext(out_path)[0] + ".json"
    if os.path.exists(json_path):
        try:
            with open(json_path, encoding="utf-8") as fh:
                old = json.load(fh)
            if old.get("registry_fingerprint") == meta["registry_fingerprint"]:
                meta["previous_evaluation"] = old.get("evaluation")
        except (OSError, json.JSONDecodeError):
            pass
    with open(json_path, "w", encoding="utf-8") as fh:
        json.dump(meta, fh, indent=1)
    return meta


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--out", required=True, help="path of the .onnx file; metadata goes beside it (.json)")
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    meta = export(args.ckpt, args.out)
    print(f"wrote {args.out} and {os.path.splitext(args.out)[0]}.json; "
          f"torch/onnxruntime max abs diff {meta['export_check']['max_abs_diff']:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
