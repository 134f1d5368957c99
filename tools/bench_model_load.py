"""What the model-file checks cost (issue 32): load_model("furniture") with its pair stage,
parameter stage and gate, by this tree and by an older one, paired (old, new, old, new, ...),
each load in a fresh process; then each file read plainly (json.load, np.load) against its
checked read (addon/model_files.py), paired in one process; prints the medians, the sha256's
own time, a speed probe and the load average.

    git archive e8ee896 | (mkdir -p /tmp/models_base && tar -x -C /tmp/models_base)
    nice -n 10 .venv/bin/python tools/bench_model_load.py --base /tmp/models_base --reps 7

Both trees load the same files: this tree's onnx/ (the older code ignores model_sha256).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)

CHILD = r"""
import json, sys, time
sys.path.insert(0, {tools!r})
from fuzz_readers import _import_root
_import_root({root!r})
import onnxruntime  # imported before the clock, as the add-on has it loaded
from scan_to_cad.addon import gate
from scan_to_cad.addon.inference import load_model
path = {path!r}
t = time.perf_counter()
m = load_model(path)
g = gate.load_gate(path)
t_load = time.perf_counter() - t
import hashlib
t = time.perf_counter()
hashlib.sha256(open(path, "rb").read()).hexdigest()
print(json.dumps({{"load": t_load, "sha": time.perf_counter() - t, "stages": [m.detail is not None,
                  m.params_stage is not None, g is not None]}}))
"""


def one(root: str) -> dict:
    code = CHILD.format(tools=HERE, root=root, path=os.path.join(REPO, "onnx", "furniture.onnx"))
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="the older scan_to_cad tree (git archive of a commit)")
    ap.add_argument("--reps", type=int, default=7)
    args = ap.parse_args(argv)
    from scan_to_cad.training.results_doc import machine_info, speed_probe

    probe = speed_probe()
    res = {"old": [], "new": []}
    for _ in range(args.reps):
        res["old"].append(one(args.base))
        res["new"].append(one(REPO))
    old = statistics.median(r["load"] for r in res["old"])
    new = statistics.median(r["load"] for r in res["new"])
    sha = statistics.median(r["sha"] for r in res["new"])
    parts = file_parts(args.reps)
    print(f"{machine_info()}; speed probe {probe:.1f} ms (before), {speed_probe():.1f} ms (after); "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"load_model('furniture') + load_gate, median of {args.reps} fresh processes each: "
          f"old {old * 1000:.0f} ms, new {new * 1000:.0f} ms ({(new - old) * 1000:+.0f} ms); "
          f"sha256 of the 2.4 MB .onnx {sha * 1000:.1f} ms; stages loaded {res['new'][0]['stages']}")
    print("per file, in one process, paired, median ms: " + "; ".join(
        f"{name} {plain:.0f} -> {checked:.0f}" for name, (plain, checked) in parts.items()))
    return 0


def file_parts(reps: int) -> dict:
    """{file: (plain read ms, checked read ms)}: json.load / np.load against model_files' reads
    with their schema checks, alternately in this process."""
    import json as json_mod

    import numpy as np

    from scan_to_cad.addon import model_files as mf

    onnx = os.path.join(REPO, "onnx")

    def npz(p):
        with np.load(p, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    def checked_json(p, check):
        check(mf.read_json(p, "x"), p)

    cases = {"furniture.json": (lambda p: json_mod.load(open(p)), lambda p: checked_json(p, mf.check_metadata_file)),
             "detail.json": (lambda p: json_mod.load(open(p)), lambda p: checked_json(p, mf.check_detail_file)),
             "gate.json": (lambda p: json_mod.load(open(p)), lambda p: checked_json(p, mf.check_gate_file)),
             "params.npz": (npz, mf.read_params_file)}
    out = {}
    for name, (plain, checked) in cases.items():
        p = os.path.join(onnx, name if name.startswith("furniture") else "furniture." + name)
        t = {"plain": [], "checked": []}
        for _ in range(reps):
            for key, fn in (("plain", plain), ("checked", checked)):
                t0 = time.perf_counter()
                fn(p)
                t[key].append(time.perf_counter() - t0)
        out[name] = (statistics.median(t["plain"]) * 1000, statistics.median(t["checked"]) * 1000)
    return out


if __name__ == "__main__":
    sys.exit(main())
