"""Paired speed comparison of Model.predict between this checkout and another revision.

    .venv/bin/python -m tools.ab_inference [--base HEAD~1] [--model furniture] [--calls 600]

This machine's speed drifts by 30-40% over minutes (a shared host), so two benchmark runs
minutes apart cannot show a change of a millisecond. Here both versions run in one
process, call by call in alternating order, on the same fresh as-scanned clouds: the
base revision is checked out into a temporary git worktree and imported as a second
package. Where the two revisions ship the same .onnx file, both use one onnxruntime
session (two thread pools would compete for the 2 cores). Prints, at batch 1 and with
the 4 test-time variants Reconstruct Scene runs, each version's median and the median
of the paired differences, and whether the two gave the same outputs. Writes nothing.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from scan_to_cad.addon.inference import ONNX_DIR, load_model
from scan_to_cad.addon.reconstruct import ReconstructSettings
from scan_to_cad.tools.bench_inference import SEED, bench_clouds
from scan_to_cad.tools.results_doc import machine_info, speed_probe

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _sha(path: str) -> str:
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


def paired(fn_base, fn_new, items: list, calls: int) -> tuple[np.ndarray, np.ndarray]:
    """Seconds per call of each, alternating which goes first; the first 10 calls warm up."""
    tb, tn = [], []
    for k in range(calls + 10):
        it = items[k % len(items)]
        for fn, acc in ((fn_base, tb), (fn_new, tn)) if k % 2 else ((fn_new, tn), (fn_base, tb)):
            t = time.perf_counter()
            fn(it)
            acc.append(time.perf_counter() - t)
    return np.array(tb[10:]), np.array(tn[10:])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", default="HEAD~1", help="git revision to compare against (default HEAD~1)")
    ap.add_argument("--model", default="furniture", choices=("furniture", "robot"))
    ap.add_argument("--calls", type=int, default=600, help="paired calls at batch 1 (a quarter with variants)")
    args = ap.parse_args(argv)
    rev = subprocess.run(["git", "-C", REPO, "rev-parse", "--short", args.base], capture_output=True, text=True)
    if rev.returncode != 0:
        ap.error(f"unknown revision {args.base!r}: {rev.stderr.strip()}")
    with tempfile.TemporaryDirectory() as tmp:
        tree = os.path.join(tmp, "s2c_base")
        subprocess.run(["git", "-C", REPO, "worktree", "add", "--detach", "-q", tree, args.base], check=True)
        try:
            sys.path.insert(0, tmp)
            import s2c_base.addon.inference as base_inference

            new_path = os.path.join(ONNX_DIR, f"{args.model}.onnx")
            base_path = os.path.join(tree, "onnx", f"{args.model}.onnx")
            mb = base_inference.load_model(base_path, threads=2)
            mn = load_model(new_path, threads=2)
            shared = _sha(base_path) == _sha(new_path)
            if shared:
                mn.session = mb.session
            clouds, _ = bench_clouds(args.model, max(2, 48 // len(mn.classes)), SEED + (args.model == "robot"))
            print(f"ab_inference: {args.model}, base {args.base} ({rev.stdout.strip()}) against this checkout; "
                  f"{machine_info()}; speed probe {speed_probe():.1f} ms; "
                  f"{'one onnxruntime session for both' if shared else 'two onnxruntime sessions (the models differ)'}")
            n_var = ReconstructSettings().test_time_variants
            for variants, calls in ((1, args.calls), (n_var, max(20, args.calls // 4))):
                same = all(np.array_equal(a.params, b.params) and a.class_name == b.class_name
                           for c in clouds for a, b in zip(mb.predict([c], variants=variants),
                                                           mn.predict([c], variants=variants)))
                tb, tn = paired(lambda c: mb.predict([c], variants=variants),
                                lambda c: mn.predict([c], variants=variants), clouds, calls)
                print(f"  batch 1, {variants} variant(s), {calls} paired calls: base {np.median(tb) * 1e3:.2f} ms, "
                      f"this checkout {np.median(tn) * 1e3:.2f} ms, median paired difference "
                      f"{np.median(tb - tn) * 1e3:+.2f} ms (positive: this checkout is faster); "
                      f"outputs {'the same' if same else 'DIFFERENT'} on all {len(clouds)} clouds")
        finally:
            sys.path.remove(tmp)
            subprocess.run(["git", "-C", REPO, "worktree", "remove", "--force", tree], check=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
