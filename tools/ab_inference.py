"""Paired speed comparison of Model.predict between this checkout and another revision.

    .venv/bin/python -m tools.ab_inference [--base HEAD~1] [--model furniture] [--calls 600]

This machine's speed drifts by 30-40% over minutes (a shared host), so two benchmark runs
minutes apart cannot show a change of a millisecond. Here both versions run in one
process, in alternating blocks of BLOCK calls on the same fresh as-scanned clouds: the
base revision is checked out into a temporary git worktree and imported as a second
package, and each version loads the model its own way (its own onnxruntime session and
options). The first WARM calls of each block are not counted, so what the other version
left running (onnxruntime's threads winding down) does not count against it. Prints, at
batch 1 and with the 4 test-time variants Reconstruct Scene runs, each version's median
per call, the median of the blocks' paired differences, and whether the two gave the
same outputs. Writes nothing.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from scan_to_cad.addon.detail import model_sha256
from scan_to_cad.addon.inference import ONNX_DIR, load_model
from scan_to_cad.addon.reconstruct import ReconstructSettings
from scan_to_cad.tools.bench_inference import SEED, bench_clouds
from scan_to_cad.tools.results_doc import machine_info, speed_probe

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def import_tree(name: str, tree: str):
    """The checkout `tree` as the package `name` (its modules import each other relatively),
    without putting it on sys.path; forget_tree(name) unloads it."""
    spec = importlib.util.spec_from_file_location(name, os.path.join(tree, "__init__.py"),
                                                  submodule_search_locations=[tree])
    package = importlib.util.module_from_spec(spec)
    sys.modules[name] = package
    spec.loader.exec_module(package)
    return package


def forget_tree(name: str) -> None:
    for key in [k for k in sys.modules if k == name or k.startswith(name + ".")]:
        del sys.modules[key]


BLOCK, WARM = 24, 4


def paired(fn_base, fn_new, items: list, calls: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seconds per counted call of each, the blocks' median differences base - new), in
    alternating blocks (which goes first alternates too)."""
    tb, tn, diffs = [], [], []
    for b in range(max(2, calls // (BLOCK - WARM))):
        med = {}
        for name, fn, acc in (("base", fn_base, tb), ("new", fn_new, tn)) if b % 2 else \
                (("new", fn_new, tn), ("base", fn_base, tb)):
            block = []
            for k in range(BLOCK):
                it = items[(b * BLOCK + k) % len(items)]
                t = time.perf_counter()
                fn(it)
                block.append(time.perf_counter() - t)
            acc += block[WARM:]
            med[name] = float(np.median(block[WARM:]))
        diffs.append(med["base"] - med["new"])
    return np.array(tb), np.array(tn), np.array(diffs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", default="HEAD~1", help="git revision to compare against (default HEAD~1)")
    ap.add_argument("--model", default="furniture", choices=("furniture", "robot"))
    ap.add_argument("--calls", type=int, default=600, help="counted calls of each at batch 1 (a quarter "
                                                           "with variants)")
    args = ap.parse_args(argv)
    rev = subprocess.run(["git", "-C", REPO, "rev-parse", "--short", args.base], capture_output=True, text=True)
    if rev.returncode != 0:
        ap.error(f"unknown revision {args.base!r}: {rev.stderr.strip()}")
    with tempfile.TemporaryDirectory() as tmp:
        tree = os.path.join(tmp, "s2c_base")
        subprocess.run(["git", "-C", REPO, "worktree", "add", "--detach", "-q", tree, args.base], check=True)
        try:
            import_tree("s2c_base", tree)
            base_inference = importlib.import_module("s2c_base.addon.inference")

            new_path = os.path.join(ONNX_DIR, f"{args.model}.onnx")
            base_path = os.path.join(tree, "onnx", f"{args.model}.onnx")
            mb = base_inference.load_model(base_path, threads=2)
            mn = load_model(new_path, threads=2)
            clouds, _ = bench_clouds(args.model, max(2, 48 // len(mn.classes)), SEED + (args.model == "robot"))
            print(f"ab_inference: {args.model}, base {args.base} ({rev.stdout.strip()}) against this checkout; "
                  f"{machine_info()}; speed probe {speed_probe():.1f} ms; "
                  f"{'the same' if model_sha256(base_path) == model_sha256(new_path) else 'different'} .onnx files")
            n_var = ReconstructSettings().test_time_variants
            for variants, calls in ((1, args.calls), (n_var, max(20, args.calls // 4))):
                same = all(np.array_equal(a.params, b.params) and a.class_name == b.class_name
                           for c in clouds for a, b in zip(mb.predict([c], variants=variants),
                                                           mn.predict([c], variants=variants)))
                tb, tn, diffs = paired(lambda c: mb.predict([c], variants=variants),
                                       lambda c: mn.predict([c], variants=variants), clouds, calls)
                print(f"  batch 1, {variants} variant(s), {len(tb)} calls each in {len(diffs)} block pairs: base "
                      f"{np.median(tb) * 1e3:.2f} ms, this checkout {np.median(tn) * 1e3:.2f} ms, median paired "
                      f"block difference {np.median(diffs) * 1e3:+.2f} ms (positive: this checkout is faster); "
                      f"outputs {'the same' if same else 'DIFFERENT'} on all {len(clouds)} clouds")
        finally:
            forget_tree("s2c_base")
            subprocess.run(["git", "-C", REPO, "worktree", "remove", "--force", tree], check=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
