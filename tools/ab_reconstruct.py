"""A/B check of the reconstruction: the same reports, to the bit, before and after a change
that must not change behaviour (a refactor).

    # the code to compare against, as a package of its own:
    git worktree add /tmp/s2c_base HEAD
    mkdir -p /tmp/s2c_basepkg && ln -s /tmp/s2c_base /tmp/s2c_basepkg/scan_to_cad
    PYTHONPATH=/tmp/s2c_basepkg .venv/bin/python tools/ab_reconstruct.py --out /tmp/ab_old --rooms 10
    .venv/bin/python tools/ab_reconstruct.py --out /tmp/ab_new --rooms 10
    .venv/bin/python tools/ab_reconstruct.py --compare /tmp/ab_old /tmp/ab_new

Each scan (samples/room.ply and the benchmark rooms of tools/bench_reconstruct.py, seeds
200000.., generated once into --rooms-dir with ``python -m scan_to_cad rooms`` and shared
by both runs) goes through the CLI's ``reconstruct`` command in this process; its JSON
report is written without the timing fields (in the report's own key order), then what it
rounds: every fitted object's parameters, matrix and deviations at full precision, and
the scan's per-point attributes (deviation, cluster row) as SHA-256 digests. Two runs
agree when every file is byte-identical (--compare, or ``diff -r``).

A change that is meant to change the fits (a faster search) is measured instead with
--paired: both versions in one process (the base checkout imported as a package of its
own, tools/ab_inference.import_tree), each room reconstructed by one then the other (the
order alternating room by room), the same Evaluator for both; prints per version the
objects' quality as tools/bench_reconstruct.py scores it (recall, precision, class
accuracy, Erm before / after refinement), the stage times summed over the rooms (wall)
and the process CPU time of the reconstruct() calls, with the load average and speed
probe before and after:

    .venv/bin/python tools/ab_reconstruct.py --paired /tmp/s2c_base --seed 240000 --count 5 [--speed]

(--speed adds the 1M-point speed room of bench (c), --speed-repeats times each; rooms are
generated once into --rooms-dir.)
"""
from __future__ import annotations

import argparse
import glob
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time

ROOM_SEED = 200000  # tools/bench_reconstruct.py ROOM_SEED: the benchmark rooms (a)
HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SAMPLE = os.path.join(HERE, "samples", "room.ply")


def ensure_rooms(rooms_dir: str, n: int) -> list[str]:
    """The first n benchmark rooms' .ply files, generated where missing."""
    paths = [os.path.join(rooms_dir, f"room_{ROOM_SEED + k}.ply") for k in range(n)]
    missing = [k for k, p in enumerate(paths) if not os.path.isfile(p)]
    for k in missing:
        subprocess.run([sys.executable, "-m", "scan_to_cad", "rooms", "--seed", str(ROOM_SEED + k),
                        "--count", "1", "--out", rooms_dir], check=True)
    return paths


def _digest(a) -> str:
    import numpy as np

    a = np.ascontiguousarray(a)
    return f"{a.dtype.str}{list(a.shape)}:{hashlib.sha256(a.tobytes()).hexdigest()}"


def _full(job, scan) -> dict:
    """What the report rounds, at full precision (floats as hex)."""
    import numpy as np

    from scan_to_cad.operators import jobs

    def attr(name, dtype):
        a = scan.data.attributes[name]
        out = np.empty(len(a.data), dtype=dtype)
        a.data.foreach_get("value", out)
        return out

    r = job.result
    return {"objects": [{"class": o.class_name, "params": {k: float(v).hex() for k, v in o.params.items()},
                         "matrix": [float(v).hex() for v in np.asarray(o.matrix).ravel()],
                         "mean_dev": float(o.mean_dev).hex(), "fitness": float(o.fitness).hex(),
                         "point_indices": _digest(o.point_indices), "deviations": _digest(o.deviations)}
                        for o in r.objects],
            "unidentified": [{"reason": c.reason, "point_indices": _digest(c.point_indices),
                              "tried": [[n, float(p).hex(), float(s).hex()] for n, p, s in c.tried]}
                             for c in r.unidentified],
            "up_rotation": [float(v).hex() for v in np.asarray(r.up_rotation).ravel()],
            "scan_deviation": _digest(attr(jobs.DEVIATION_ATTRIBUTE, np.float32)),
            "scan_cluster": _digest(attr(jobs.CLUSTER_ATTRIBUTE, np.int32))}


def run(scans: list[str], out_dir: str) -> None:
    import scan_to_cad
    from scan_to_cad import cli
    from scan_to_cad.operators import jobs

    print(f"scan_to_cad from {os.path.dirname(scan_to_cad.__file__)}", flush=True)
    os.makedirs(out_dir, exist_ok=True)
    captured = {}
    real = jobs.reconstruct_scene

    def capturing(obj, *args, **kw):  # the job and the scan object, for _full
        captured["job"] = job = real(obj, *args, **kw)
        captured["scan"] = obj
        return job

    jobs.reconstruct_scene = capturing
    with tempfile.TemporaryDirectory() as tmp:
        for scan in scans:
            name = os.path.splitext(os.path.basename(scan))[0]
            report = os.path.join(tmp, name + ".json")
            t = time.perf_counter()
            code = cli.main(["reconstruct", scan, "-o", os.path.join(tmp, name + ".blend"), "--report", report])
            if code != 0:
                raise SystemExit(f"{scan}: exit code {code}")
            with open(report, encoding="utf-8") as fh:
                rep = json.load(fh)
            rep.pop("timings_s", None)
            rep["full_precision"] = _full(captured["job"], captured["scan"])
            with open(os.path.join(out_dir, name + ".json"), "w", encoding="utf-8") as fh:
                json.dump(rep, fh, indent=1)
                fh.write("\n")
            print(f"{name}: {len(rep['objects'])} objects, {len(rep['unidentified'])} unidentified "
                  f"({time.perf_counter() - t:.1f} s)", flush=True)


def compare(a: str, b: str) -> int:
    """Byte-compare the reports both folders hold; those in one only are listed (a quick run
    of fewer rooms against a full one)."""
    names = {d: {os.path.basename(p) for p in glob.glob(os.path.join(d, "*.json"))} for d in (a, b)}
    both = sorted(names[a] & names[b])
    for d, other in ((a, b), (b, a)):
        for n in sorted(names[d] - names[other]):
            print(f"{n}: only in {d}")
    bad = 0
    for n in both:
        with open(os.path.join(a, n), "rb") as fa, open(os.path.join(b, n), "rb") as fb:
            same = fa.read() == fb.read()
        print(f"{n}: {'identical' if same else 'DIFFERENT'}")
        bad += not same
    print(f"{len(both) - bad} of {len(both)} identical")
    return 1 if bad or not both else 0


def _cached_room(rooms_dir: str, seed: int, ev, registry, **kw):
    """A synthetic room (addon.rooms.make_room), generated once into rooms_dir."""
    from scan_to_cad.addon import rooms

    base = os.path.join(rooms_dir, f"paired_{seed}" + "".join(f"_{k}{v}" for k, v in sorted(kw.items())))
    if not os.path.isfile(base + ".json"):
        rooms.save_room(rooms.make_room(seed, ev, registry=registry, **kw), base, registry)
    return rooms.load_room(base + ".json", registry)


def _overridden(settings, items: list[str]):
    """settings with the NAME=VALUE items applied (the CLI's --setting parsing and checks)."""
    if items:
        from scan_to_cad.operators import jobs

        jobs.override_settings(settings, jobs.setting_items(items))
        settings.validate()
    return settings


def paired(base_tree: str, seeds: list[int], rooms_dir: str, speed: bool, repeats: int,
           new_settings: list[str] = (), room_kw: dict | None = None) -> dict:
    """Both versions on the same rooms, alternating; prints the quality and time of each (see the
    module doc) and returns {version: bench_reconstruct.summarise of its rooms}."""
    import numpy as np

    from scan_to_cad.addon.inference import load_model
    from scan_to_cad.addon.reconstruct import ReconstructSettings, reconstruct
    from scan_to_cad.addon.registry import load_registry
    from scan_to_cad.operators.templates import Evaluator
    from scan_to_cad.tools import bench_reconstruct as bench
    from scan_to_cad.tools.ab_inference import forget_tree, import_tree

    os.makedirs(rooms_dir, exist_ok=True)
    import_tree("s2c_base", base_tree)
    try:
        import importlib

        base_rec = importlib.import_module("s2c_base.addon.reconstruct")
        base_inf = importlib.import_module("s2c_base.addon.inference")
        base_reg = importlib.import_module("s2c_base.addon.registry").load_registry()
        registry = load_registry()
        onnx = {n: os.path.join(HERE, "onnx", f"{n}.onnx") for n in ("furniture", "robot")}
        versions = {
            "base": (base_rec.reconstruct, base_rec.ReconstructSettings(), base_reg,
                     {n: base_inf.load_model(p, base_reg) for n, p in onnx.items() if os.path.isfile(p)}),
            "new": (reconstruct, _overridden(ReconstructSettings(), new_settings), registry,
                    {n: load_model(p, registry) for n, p in onnx.items() if os.path.isfile(p)})}
        print(f"paired: base {base_tree} against this checkout (settings {list(new_settings) or 'default'}); "
              f"{bench.cpu_load()}", flush=True)
        evals = {v: [] for v in versions}
        wall = {v: {} for v in versions}
        cpu = {v: 0.0 for v in versions}
        with Evaluator(registry) as ev:
            jobs = []
            for s in seeds:
                room = _cached_room(rooms_dir, s, ev, registry, **(room_kw or {}))
                jobs.append((s, "room", room, room.points))
            if speed:
                room = _cached_room(rooms_dir, bench.SPEED_SEED, ev, registry, n_instances=8, n_sensors=5)
                pts = bench.resize_cloud(room.points, 1_000_000, np.random.default_rng(0))
                jobs += [(bench.SPEED_SEED, "speed", room, pts)] * repeats
            for j, (seed, kind, room, pts) in enumerate(jobs):
                line = []
                for v in (("base", "new") if j % 2 == 0 else ("new", "base")):
                    fn, settings, reg, models = versions[v]
                    c0 = time.process_time()
                    res = fn(np.asarray(pts, dtype=np.float64), models, ev, settings, registry=reg)
                    c = time.process_time() - c0
                    key = "speed" if kind == "speed" else "rooms"
                    cpu[v] += c if key == "rooms" else 0.0
                    for k, t in res.timings.items():
                        wall[v].setdefault(key, {}).setdefault(k, []).append(t)
                    wall[v].setdefault(key + "_cpu", {}).setdefault("total", []).append(c)
                    if kind == "room":
                        evals[v].append(bench.evaluate_room(res, room, registry))
                    line.append(f"{v} {len(res.objects)} objects {res.timings['total']:.2f} s (cpu {c:.2f} s)")
                print(f"  {kind} {seed}: " + "; ".join(line), flush=True)
        summaries = {}
        for v in versions:
            out = [f"{v}:"]
            if evals[v]:
                sm = summaries[v] = bench.summarise(evals[v], registry)
                out.append(f"recall {sm['recall']:.3f} precision {sm['precision']:.3f} class accuracy "
                           f"{sm['class_accuracy']:.3f} Erm {sm['Erm_before']:.4f} -> {sm['Erm_after']:.4f} "
                           f"mean dev {sm['mean_dev_before'] * 1e3:.2f} -> {sm['mean_dev'] * 1e3:.2f} mm "
                           f"({sm['matched']}/{sm['truth']} matched, {sm['objects']} fitted); rooms cpu {cpu[v]:.1f} s")
                out.append("Erm per class (before -> after): " + ", ".join(
                    f"{c} {b:.3f} -> {a:.3f}" for c, (b, a) in sm["Erm_per_class"].items()))
            for key, stages in wall[v].items():
                agg = np.median if key.startswith("speed") else np.sum
                out.append(f"{key} ({'median' if agg is np.median else 'sum'}): " + " ".join(
                    f"{k} {agg(t):.2f}" for k, t in stages.items()))
            print("\n  ".join(out), flush=True)
        print(f"end: {bench.cpu_load()}", flush=True)
    finally:
        forget_tree("s2c_base")
    return summaries


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", help="folder for the stripped reports")
    ap.add_argument("--rooms", type=int, default=2, help="benchmark rooms besides the sample room (default 2)")
    ap.add_argument("--rooms-dir", default=os.path.join(tempfile.gettempdir(), "ab_rooms"),
                    help="where the benchmark rooms are (generated once where missing)")
    ap.add_argument("--no-sample", action="store_true", help="leave out samples/room.ply")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two --out folders and exit")
    ap.add_argument("--paired", metavar="TREE", help="a checkout of the base to compare with (see above)")
    ap.add_argument("--seed", type=int, default=240000, help="--paired: first room seed (default 240000, tuning)")
    ap.add_argument("--count", type=int, default=5, help="--paired: rooms (default 5)")
    ap.add_argument("--speed", action="store_true", help="--paired: also the 1M-point speed room")
    ap.add_argument("--speed-repeats", type=int, default=2, help="--paired --speed: runs of it per version")
    ap.add_argument("--setting", action="append", default=[], metavar="NAME=VALUE",
                    help="--paired: a ReconstructSettings field of this checkout's runs (JSON value)")
    args = ap.parse_args(argv)
    if args.paired:
        paired(os.path.abspath(args.paired), list(range(args.seed, args.seed + args.count)),
               args.rooms_dir, args.speed, args.speed_repeats, args.setting)
        return 0
    if args.compare:
        return compare(*args.compare)
    if not args.out:
        ap.error("--out is needed (or --compare A B)")
    scans = ([] if args.no_sample else [SAMPLE]) + ensure_rooms(args.rooms_dir, args.rooms)
    run(scans, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
