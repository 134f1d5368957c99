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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", help="folder for the stripped reports")
    ap.add_argument("--rooms", type=int, default=2, help="benchmark rooms besides the sample room (default 2)")
    ap.add_argument("--rooms-dir", default=os.path.join(tempfile.gettempdir(), "ab_rooms"),
                    help="where the benchmark rooms are (generated once where missing)")
    ap.add_argument("--no-sample", action="store_true", help="leave out samples/room.ply")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two --out folders and exit")
    args = ap.parse_args(argv)
    if args.compare:
        return compare(*args.compare)
    if not args.out:
        ap.error("--out is needed (or --compare A B)")
    scans = ([] if args.no_sample else [SAMPLE]) + ensure_rooms(args.rooms_dir, args.rooms)
    run(scans, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
