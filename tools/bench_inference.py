"""Benchmark: the shipped models through onnxruntime on 2 threads (target: <= 10 ms per
object at batch 1, preprocessing included), and the throughput at batch 16.

    .venv/bin/python -m tools.bench_inference [--onnx-dir onnx] [--calls 200] [--no-write]

Input: fresh as-scanned clouds (kinect, 2048 points, seed 888000) generated through
addon.datagen. Per model: preprocessing alone (Model.inputs), onnxruntime alone
(Model.run on prepared inputs) and the whole Model.predict, per call at batch 1
(median and 90th percentile over --calls calls), then objects per second at batch 16.
Writes its docs/results.md section between <!-- bench_inference:start/end -->.
"""
from __future__ import annotations

import argparse
import glob
import os
import tempfile
import time

import numpy as np

from scan_to_cad.addon.datagen import generate_dataset, load_shard
from scan_to_cad.addon.inference import ONNX_DIR, load_model
from scan_to_cad.addon.reconstruct import ReconstructSettings
from scan_to_cad.tools.results_doc import RESULTS as RESULTS_MD, machine_info, speed_note
from scan_to_cad.tools.results_doc import update_section as write_section

TARGET_MS = 10.0
THREADS = 2
SEED = 888000


def bench_clouds(which: str, per_class: int, seed: int) -> tuple[list[np.ndarray], list[str]]:
    """Fresh as-scanned clouds and their true class names."""
    with tempfile.TemporaryDirectory() as tmp:
        from scan_to_cad.operators.templates import Evaluator  # bpy

        m = generate_dataset(which, per_class, tmp, seed=seed, mode="as-scanned", n_points=2048, workers=1,
                             sensor="kinect", evaluate_factory=Evaluator)
        shards = [load_shard(p) for p in sorted(glob.glob(os.path.join(tmp, "shard_*.npz")))]
    return ([c for s in shards for c in s["points"]],
            [m["classes"][int(i)] for s in shards for i in s["class_index"]])


def per_call_ms(fn, items: list, calls: int) -> np.ndarray:
    fn(items[0])  # warm-up
    out = np.empty(calls)
    for k in range(calls):
        it = items[k % len(items)]
        t = time.perf_counter()
        fn(it)
        out[k] = (time.perf_counter() - t) * 1e3
    return out


def bench_model(name: str, onnx_dir: str, calls: int) -> dict:
    model = load_model(os.path.join(onnx_dir, f"{name}.onnx"), threads=THREADS)
    per_class = max(2, 48 // len(model.classes))
    clouds, truth = bench_clouds(name, per_class, SEED + (name == "robot"))
    feeds = [model.inputs([c]) for c in clouds]
    pre = per_call_ms(lambda c: model.inputs([c]), clouds, calls)
    ort_ms = per_call_ms(model.run, feeds, calls)
    total = per_call_ms(lambda c: model.predict([c]), clouds, calls)
    # A pair stage runs only where the top class is one of its pair: its worst case.
    in_pairs = {c for pr in (model.detail.pairs if model.detail is not None else []) for c in pr}
    pair = [c for c, t in zip(clouds, truth) if t in in_pairs]
    pair_total = per_call_ms(lambda c: model.predict([c]), pair, calls) if pair else None
    stages = [n for n, st in (("pair stage", model.detail), ("parameter stage", model.params_stage)) if st]
    alone = load_model(os.path.join(onnx_dir, f"{name}.onnx"), threads=THREADS, detail=False) if stages else None
    alone_total = per_call_ms(lambda c: alone.predict([c]), clouds, calls) if alone else None
    batches = [clouds[i:i + 16] for i in range(0, len(clouds) - 15, 16)] or [clouds[:16]]
    bfeeds = [model.inputs(b) for b in batches]
    n_rep = max(1, calls // 16)
    b_total = per_call_ms(model.predict, batches, n_rep)
    b_ort = per_call_ms(model.run, bfeeds, n_rep)
    # As Reconstruct Scene runs it: the cloud and its test-time variants in one call.
    n_var = ReconstructSettings().test_time_variants
    var_total = per_call_ms(lambda c: model.predict([c], variants=n_var), clouds, calls)
    var_b = per_call_ms(lambda b: model.predict(b, variants=n_var), batches, n_rep)
    bs = len(batches[0])
    stat = lambda a: {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)),  # noqa: E731
                      "mean_ms": float(a.mean())}
    return {"name": name, "input": model.input, "classes": len(model.classes), "clouds": len(clouds),
            "grid": model.settings["grid"], "preprocess": stat(pre), "onnxruntime": stat(ort_ms),
            "predict": stat(total), "batch": bs,
            "detail_pair": sorted(in_pairs) if pair else None,
            "predict_pair": stat(pair_total) if pair else None,
            "stages": stages, "predict_network_only": stat(alone_total) if alone else None,
            "batch16_hz": float(bs / np.median(b_total) * 1e3),
            "variants": n_var, "predict_variants": stat(var_total),
            "batch16_variants_hz": float(bs / np.median(var_b) * 1e3),
            "batch16_onnxruntime_hz": float(bs / np.median(b_ort) * 1e3)}


def report(results: list[dict], calls: int, cmd: str) -> str:
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    out = ["## Inference benchmark (onnxruntime CPU, 2 threads)", "",
           f"Written by `{cmd}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} "
           f"({machine_info()}; load average {load} at the end, {speed_note()}; a shared machine: "
           f"other processes compete for the same cores). Clouds: fresh as-scanned kinect clouds of "
           f"2048 points (seed {SEED}). Batch 1: median (90th percentile) over {calls} calls.", "",
           "| model | preprocessing (ms) | onnxruntime only (ms) | Model.predict, batch 1 (ms) "
           "| <= 10 ms incl. preprocessing | batch 16, whole predict (objects/s) | batch 16, onnxruntime only (objects/s) |",
           "|---|---:|---:|---:|---|---:|---:|"]
    for r in results:
        ok = r["predict"]["median_ms"] <= TARGET_MS
        f = lambda s: f"{s['median_ms']:.2f} ({s['p90_ms']:.2f})"  # noqa: E731
        out.append(f"| {r['name']} ({r['input']}, grid {r['grid']}) | {f(r['preprocess'])} | {f(r['onnxruntime'])} "
                   f"| {f(r['predict'])} | {'**met**' if ok else '**missed**'} | {r['batch16_hz']:.0f} "
                   f"| {r['batch16_onnxruntime_hz']:.0f} |")
    for r in results:
        if r.get("predict_network_only"):
            out += ["", f"{r['name']}: Model.predict includes the detail stages ({' and '.join(r['stages'])}, "
                    f"addon/detail.py; the parameter stage measures every cloud); the network alone "
                    f"(load_model(..., detail=False)) takes {r['predict_network_only']['median_ms']:.2f} ms "
                    f"median ({r['predict_network_only']['p90_ms']:.2f} ms 90th percentile) at batch 1."]
        if r.get("predict_variants"):
            v = r["predict_variants"]
            out += ["", f"{r['name']}: with the {r['variants']} test-time variants Reconstruct Scene runs "
                    f"(ReconstructSettings.test_time_variants; Model.predict(..., variants={r['variants']})): "
                    f"{v['median_ms']:.2f} ms median ({v['p90_ms']:.2f} ms 90th percentile) at batch 1, "
                    f"{r['batch16_variants_hz']:.0f} objects/s at batch 16."]
        if r.get("predict_pair"):
            ok = r["predict_pair"]["median_ms"] <= TARGET_MS
            out += ["", f"{r['name']}: Model.predict at batch 1 on the {', '.join(r['detail_pair'])} clouds "
                    f"alone, where a pair stage (addon/detail.py) runs after the network: "
                    f"{r['predict_pair']['median_ms']:.2f} ms median ({r['predict_pair']['p90_ms']:.2f} ms "
                    f"90th percentile), {'within' if ok else '**over**'} the {TARGET_MS:.0f} ms target."]
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--onnx-dir", default=ONNX_DIR)
    ap.add_argument("--models", default="furniture,robot")
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--results", default=RESULTS_MD)
    ap.add_argument("--no-write", action="store_true")
    a = ap.parse_args(argv)
    results = []
    for name in [m.strip() for m in a.models.split(",") if m.strip()]:
        if not os.path.exists(os.path.join(a.onnx_dir, f"{name}.onnx")):
            print(f"{name}: no model in {a.onnx_dir}; skipped")
            continue
        r = bench_model(name, a.onnx_dir, a.calls)
        results.append(r)
        print(f"{name}: preprocessing {r['preprocess']['median_ms']:.2f} ms, onnxruntime "
              f"{r['onnxruntime']['median_ms']:.2f} ms, predict {r['predict']['median_ms']:.2f} ms per object "
              f"at batch 1 (target <= {TARGET_MS:.0f} ms: "
              f"{'PASS' if r['predict']['median_ms'] <= TARGET_MS else 'MISS'}); batch 16: "
              f"{r['batch16_hz']:.0f} objects/s ({r['batch16_onnxruntime_hz']:.0f} onnxruntime only)"
              + (f"; detail-stage pair clouds {r['predict_pair']['median_ms']:.2f} ms" if r.get("predict_pair") else ""))
    if not results:
        print("no model to benchmark")
        return 1
    cmd = ".venv/bin/python -m tools.bench_inference" + "".join(
        f" {x}" for x in (argv if argv is not None else __import__("sys").argv[1:]))
    text = report(results, a.calls, cmd)
    print(text)
    if not a.no_write:
        write_section("bench_inference", text, a.results)
        print(f"wrote {a.results}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
