"""Seeded fuzzing of the model files (addon/model_files.py and its loaders, issue 32).

Each case copies the shipped furniture model (furniture.onnx, .json, .detail.json, .gate.json,
.params.npz) or the robot model (robot.onnx, .json) into a case folder and mutates one or two of
its files: JSON files by structure (a field deleted, or replaced by {}, [], [{}], a string, -1,
2^63, 1e308, NaN, a 100,000-deep nesting, a list of 10^6; a list cut or extended) or by bytes
(bit flips, truncations, insertions, splices); the .npz by member (an array's dtype, shape or
header changed, a pickled object array, a zip-bomb member claiming GBs, a member dropped, its
JSON meta mutated as above) or by bytes; the .onnx by bytes, with its metadata's sha256 kept
(so the check refuses it) or removed (an older export: onnxruntime reads the mutated graph).
A worker process loads the model with its stages and gate (inference.load_model,
gate.load_gate) and, where that succeeds, predicts three clouds and asks the gate about two
rows, under a watchdog (--timeout) and a memory cap (RLIMIT_AS, --mem-mb above the worker's
size after its imports); a worker that hangs or dies is replaced.

Outcomes: ok (loaded and ran), refused (one clear ScanToCADError line), crash (any other
exception, or a ScanToCADError with an empty or multi-line message), memory (MemoryError under
the cap), hang (no answer in --timeout), died (the worker killed by a signal).

    nice -n 10 .venv/bin/python tools/fuzz_models.py --cases 1000 --seed 1
    .venv/bin/python tools/fuzz_models.py --cases 300 --root /tmp/models_base  # older code (git archive)
    ... --write   puts the figures in docs/results.md (the fuzz_models section)

One worker, one core; the whole run is a pure function of --seed and --cases.
"""
from __future__ import annotations

import argparse
import collections
import io
import json
import os
import random
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zipfile

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
ONNX = os.path.join(REPO, "onnx")
MARK_BEGIN, MARK_END = "<!-- fuzz_models -->", "<!-- /fuzz_models -->"
FURNITURE = ("furniture.onnx", "furniture.json", "furniture.detail.json", "furniture.gate.json",
             "furniture.params.npz")
ROBOT = ("robot.onnx", "robot.json")


# ------------------------------------------------------------------ worker

def _import_root(root: str) -> None:
    """`import scan_to_cad` loads the tree at `root` (fuzz_readers._import_root, loaded by path)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("_fuzz_readers", os.path.join(HERE, "fuzz_readers.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod._import_root(root)


def worker(mem_mb: int, root: str = REPO) -> None:
    """Load the models named on stdin (one .onnx path a line) and run them; one JSON line each."""
    import resource
    import traceback

    _import_root(root)
    import numpy as np
    import onnxruntime  # noqa: F401  (imported before the cap and the clock)
    from scan_to_cad.addon import gate as gate_mod
    from scan_to_cad.addon.errors import ScanToCADError
    from scan_to_cad.addon.inference import load_model

    rng = np.random.default_rng(0)
    clouds = [rng.uniform(-0.4, 0.4, (1500, 3)) * s + [0, 0, s[2] * 0.4]
              for s in ([0.5, 0.5, 0.9], [1.2, 0.8, 0.75], [0.6, 0.6, 1.1])]
    with open("/proc/self/status") as f:
        vm = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize:"))
    cap = vm + mem_mb * 2 ** 20
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))

    def where(exc: BaseException) -> str:
        frames = traceback.extract_tb(exc.__traceback__)
        mine = [fr for fr in frames if "scan_to_cad" in fr.filename or os.sep + "addon" + os.sep in fr.filename]
        fr = (mine or frames or [None])[-1]
        if fr is None:
            return "?"
        at = f"{os.path.basename(fr.filename)}:{fr.lineno} {fr.name}"
        if frames[-1] is not fr:
            at += f" -> {os.path.basename(frames[-1].filename)}:{frames[-1].lineno} {frames[-1].name}"
        return at

    def run(path: str) -> str:
        model = load_model(path, threads=1)
        g = gate_mod.load_gate(path)
        preds = model.predict(clouds)
        if len(preds) != len(clouds) or not all(np.isfinite(p.params).all() for p in preds):
            return "bad predictions"
        if g is not None:
            row = np.linspace(0.0, 1.0, len(gate_mod.FEATURE_NAMES))
            rows = np.stack([row, np.where(np.arange(len(row)) % 7 == 0, np.nan, row)])
            p = g.probability(rows)
            q = g.chair_probability(rows)
            if p.shape != (2,) or not np.isfinite(p).all() or (q is not None and not np.isfinite(q).all()):
                return "bad gate output"
        return ""

    out = sys.stdout
    for line in sys.stdin:
        path = line.rstrip("\n")
        t = time.perf_counter()
        try:
            bad = run(path)
        except MemoryError as exc:
            res = {"kind": "memory", "sig": "MemoryError " + where(exc)}
        except ScanToCADError as exc:
            msg = str(exc)
            if isinstance(exc.__cause__, MemoryError):
                res = {"kind": "memory", "sig": "MemoryError " + where(exc.__cause__)}
            elif "\n" in msg or not msg:
                res = {"kind": "crash", "sig": "ScanToCADError with an empty or multi-line message"}
            else:
                res = {"kind": "refused", "sig": msg}
        except RecursionError as exc:
            res = {"kind": "crash", "sig": "RecursionError " + where(exc)}
        except Exception as exc:  # noqa: BLE001 - what the fuzzing is for
            res = {"kind": "crash", "sig": f"{type(exc).__name__} {where(exc)}"}
        else:
            res = {"kind": "crash", "sig": bad} if bad else {"kind": "ok", "sig": ""}
        res["s"] = round(time.perf_counter() - t, 4)
        res["rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
        out.write(json.dumps(res) + "\n")
        out.flush()


class Worker:
    def __init__(self, mem_mb: int, root: str = REPO):
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        self.proc = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--worker", "--mem-mb", str(mem_mb),
                                      "--root", root],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                     text=True, bufsize=1, env=env)
        self.warm = False

    def ask(self, path: str, timeout: float) -> dict:
        try:
            self.proc.stdin.write(path + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            return self._died()
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout if self.warm else timeout + 60.0)
        if not ready:
            self.kill()
            return {"kind": "hang", "sig": "no answer in the timeout", "s": None, "rss_mb": None}
        line = self.proc.stdout.readline()
        if not line:
            return self._died()
        self.warm = True
        return json.loads(line)

    def _died(self) -> dict:
        self.kill()
        return {"kind": "died", "sig": f"worker died (exit {self.proc.returncode})", "s": None, "rss_mb": None}

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()

    def close(self) -> None:
        try:
            self.proc.stdin.close()
            self.proc.wait(timeout=10)
        except Exception:  # noqa: BLE001
            self.kill()


# --------------------------------------------------------------- mutations

HOSTILE_VALUES = [{}, [], [{}], [[]], "", "x", "0", -1, 0, 1, 2 ** 31, 2 ** 63, -(2 ** 63), 10 ** 30, 1e308,
                  -1e308, float("nan"), float("inf"), True, False, None, [1, "a"], [None], {"a": {}}, [0.5] * 3,
                  "f" * 64, "Chair_1", ["Chair_1", "Chair_1"], [-1, 2 ** 40]]


def _paths(obj, prefix=(), out=None, limit=4000):
    """Every (path) into a parsed JSON document, lists sampled at their ends (trees hold thousands)."""
    out = [] if out is None else out
    if len(out) >= limit:
        return out
    out.append(prefix)
    if isinstance(obj, dict):
        for k, v in obj.items():
            _paths(v, prefix + (k,), out, limit)
    elif isinstance(obj, list):
        idx = range(len(obj)) if len(obj) <= 6 else (0, 1, len(obj) // 2, len(obj) - 1)
        for i in idx:
            _paths(obj[i], prefix + (i,), out, limit)
    return out


def _get(obj, path):
    for k in path:
        obj = obj[k]
    return obj


def mutate_json_doc(rng: random.Random, doc, fields: list) -> tuple[object, str]:
    """One structural mutation of a parsed JSON document -> (new document, what was done)."""
    doc = json.loads(json.dumps(doc))
    path = rng.choice(fields)
    op = rng.choice(["value", "value", "value", "delete", "deep", "long", "cut", "extend", "type"])
    name = "/".join(map(str, path[-3:])) or "top"
    if op == "deep":
        value, desc = ["[" * 100_000], "deep"  # replaced by raw text when written (see write_json)
    elif op == "long":
        value, desc = [0] * rng.choice([10 ** 5, 10 ** 6]), "long list"
    else:
        value, desc = rng.choice(HOSTILE_VALUES), op
    if not path:  # the whole document
        return rng.choice([value, [doc], "@@DEEP@@"]), f"top {desc}"
    parent, key = _get(doc, path[:-1]), path[-1]
    old = parent[key]
    if op == "delete":
        del parent[key]
    elif op == "cut" and isinstance(old, list) and old:
        parent[key] = old[: rng.randrange(len(old))]
    elif op == "extend" and isinstance(old, list) and old:
        parent[key] = old + old[: rng.randint(1, max(1, min(len(old), 50)))]
    elif op == "type":
        parent[key] = str(old)[:50] if not isinstance(old, str) else [old]
    elif op == "deep":
        parent[key] = "@@DEEP@@"
    else:
        parent[key] = value
    return doc, f"{name}:{desc}"


def dump_json(doc) -> bytes:
    text = json.dumps(doc, allow_nan=True)
    return text.replace('"@@DEEP@@"', "[" * 100_000 + "]" * 100_000).encode()


def mutate_bytes(rng: random.Random, d: bytes, others: list[bytes]) -> tuple[bytes, str]:
    d = bytearray(d)
    ops = []
    for _ in range(rng.choice([1, 1, 2, 3])):
        if not d:
            break
        op = rng.choice(["flip", "flip", "truncate", "insert", "delete", "splice", "zero"])
        ops.append(op)
        i = rng.randrange(len(d))
        if op == "flip":
            for _ in range(rng.choice([1, 1, 4, 32])):
                d[rng.randrange(len(d))] ^= 1 << rng.randrange(8)
        elif op == "truncate":
            del d[rng.choice([i, rng.randrange(min(len(d), 4096)), max(len(d) - rng.randint(1, 64), 0)]):]
        elif op == "insert":
            d[i:i] = rng.choice([bytes(rng.randrange(256) for _ in range(rng.randint(1, 16))), b"\x00" * 64,
                                 b"\xff\xfe", b"[[[[", b"9" * 40])
        elif op == "delete":
            del d[i:i + rng.randint(1, 256)]
        elif op == "splice":
            o = rng.choice(others)
            j = rng.randrange(len(o))
            d = d[:i] + bytearray(o[j:j + rng.randint(1, 4096)]) + d[i:]
        elif op == "zero":
            d[i:i + rng.randint(1, 512)] = bytes(min(rng.randint(1, 512), len(d) - i))
    return bytes(d), "+".join(ops)


def _npy(array, fortran=False, shape=None, descr=None) -> bytes:
    """An .npy member; shape / descr given: a header that claims them, over the real data."""
    import numpy as np
    buf = io.BytesIO()
    if shape is None and descr is None:
        np.lib.format.write_array(buf, array, allow_pickle=True)
        return buf.getvalue()
    head = {"descr": descr or np.lib.format.dtype_to_descr(array.dtype), "fortran_order": fortran,
            "shape": tuple(shape if shape is not None else array.shape)}
    np.lib.format.write_array_header_1_0(buf, head)
    return buf.getvalue() + np.ascontiguousarray(array).tobytes()


def mutate_npz(rng: random.Random, data: bytes, meta_fields: list) -> tuple[bytes, str]:
    """A member-level mutation of the params .npz (rebuilt as a zip), or its JSON meta mutated."""
    import numpy as np
    zin = zipfile.ZipFile(io.BytesIO(data))
    members = {i.filename: zin.read(i) for i in zin.infolist()}
    arrays = [n for n in members if n != "meta.npy"]
    op = rng.choice(["meta", "meta", "meta", "dtype", "shape", "header", "pickle", "bomb", "drop", "add",
                     "values"])
    name = rng.choice(arrays)
    a = np.lib.format.read_array(io.BytesIO(members[name]))
    desc = f"{op} {name}"
    if op == "meta":
        meta = json.loads(str(np.lib.format.read_array(io.BytesIO(members["meta.npy"]))))
        bad, what = mutate_json_doc(rng, meta, meta_fields)
        members["meta.npy"] = _npy(np.array(dump_json(bad).decode()))
        desc = f"meta {what}"
    elif op == "dtype":
        members[name] = _npy(a.astype(rng.choice(["<U3", "<f2", "<c16", "|b1", "<i8", ">f8", "|u1", "<M8[s]"])))
    elif op == "shape":
        shape = rng.choice([(), (0,), a.shape[::-1], (1,) + a.shape, a.shape[:1], (a.size + 1,)])
        try:
            members[name] = _npy(a.reshape(shape)) if int(np.prod(shape)) == a.size else _npy(
                np.zeros(shape, a.dtype))
        except ValueError:
            members[name] = _npy(np.zeros(shape, a.dtype))
    elif op == "header":  # a header that lies about the data
        members[name] = _npy(a, shape=rng.choice([(a.size * 2,), (2 ** 40,), (-1,), (3, 2 ** 62)]),
                             descr=rng.choice([None, "<f8", "|O", "<V8", "x"]))
    elif op == "pickle":
        members[name] = _npy(np.array([{"x": 1}, None], dtype=object))
    elif op == "bomb":  # a deflated member that claims 2 GB of zeros (the real bytes: 8 MB)
        head = io.BytesIO()
        np.lib.format.write_array_header_1_0(head, {"descr": "<f8", "fortran_order": False, "shape": (2 ** 28,)})
        members[name] = ("BOMB", head.getvalue())
    elif op == "drop":
        del members[name]
    elif op == "add":
        members[rng.choice(["extra.npy", "readme.txt", name.replace(".npy", "/x.npy")])] = _npy(np.arange(5))
    elif op == "values":
        v = a.copy()
        if v.size:
            flat = v.reshape(-1)
            k = rng.randrange(flat.size)
            if v.dtype.kind == "f":
                flat[k] = rng.choice([np.nan, np.inf, -1e308, 1e300])
            elif v.dtype.kind in "iu":
                flat[k] = rng.choice([-1, np.iinfo(v.dtype).max, np.iinfo(v.dtype).min, 2 ** 15 - 1])
            else:
                flat[k] = not flat[k]
        members[name] = _npy(v)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for n, body in members.items():
            if isinstance(body, tuple):
                with z.open(n, "w", force_zip64=True) as fh:
                    fh.write(body[1])
                    block = bytes(2 ** 22)
                    for _ in range(2):
                        fh.write(block)
            else:
                z.writestr(n, body)
    return out.getvalue(), desc


# --------------------------------------------------------------------- run

def run(args) -> dict:
    rng = random.Random(args.seed)
    originals = {fn: open(os.path.join(ONNX, fn), "rb").read() for fn in FURNITURE + ROBOT
                 if os.path.exists(os.path.join(ONNX, fn))}
    parsed = {fn: json.loads(b) for fn, b in originals.items() if fn.endswith(".json")}
    fields = {fn: _paths(doc) for fn, doc in parsed.items()}
    import numpy as np
    with zipfile.ZipFile(io.BytesIO(originals["furniture.params.npz"])) as z:
        npz_meta = json.loads(str(np.lib.format.read_array(io.BytesIO(z.read("meta.npy")))))
    meta_fields = _paths(npz_meta)
    others = [b[:20000] for b in originals.values()]
    tmp = tempfile.mkdtemp(prefix="fuzz_models_")
    case_dir = os.path.join(tmp, "case")
    counts, refusals = collections.Counter(), collections.Counter()
    by_target = collections.defaultdict(collections.Counter)
    by_sig: dict[tuple[str, str], dict] = {}
    slowest, max_rss = (0.0, ""), 0.0
    w = Worker(args.mem_mb, args.root)
    t0 = time.perf_counter()
    try:
        for case in range(args.cases):
            model = "robot" if rng.random() < 0.15 else "furniture"
            files = ROBOT if model == "robot" else FURNITURE
            present = [fn for fn in files if fn in originals]
            content = {fn: originals[fn] for fn in present}
            descs = []
            for _ in range(1 if rng.random() < 0.8 else 2):
                fn = rng.choice(present)
                if fn.endswith(".onnx"):
                    content[fn], what = mutate_bytes(rng, content[fn], others)
                    if rng.random() < 0.3:  # an older export without the sha256: onnxruntime reads it
                        meta_fn = fn.replace(".onnx", ".json")
                        doc = json.loads(content[meta_fn])
                        doc.pop("model_sha256", None)
                        content[meta_fn] = dump_json(doc)
                        what += " (no sha256)"
                elif fn.endswith(".npz"):
                    if content[fn] is originals[fn] and rng.random() < 0.75:  # by member (of the original)
                        content[fn], what = mutate_npz(rng, content[fn], meta_fields)
                    else:
                        content[fn], what = mutate_bytes(rng, content[fn], others)
                elif content[fn] is originals[fn] and rng.random() < 0.7:  # by structure (of the original)
                    doc, what = mutate_json_doc(rng, parsed[fn], fields[fn])
                    content[fn] = dump_json(doc)
                else:
                    content[fn], what = mutate_bytes(rng, content[fn], others)
                descs.append(f"{fn.split('.', 1)[1]} {what}")
            shutil.rmtree(case_dir, ignore_errors=True)
            os.makedirs(case_dir)
            for fn, body in content.items():
                with open(os.path.join(case_dir, fn), "wb") as f:
                    f.write(body)
            res = w.ask(os.path.join(case_dir, f"{model}.onnx"), args.timeout)
            if res["kind"] in ("hang", "died"):
                w = Worker(args.mem_mb, args.root)
            counts[res["kind"]] += 1
            target = descs[0].split(" ", 1)[0] if len(descs) == 1 else "two files"
            by_target[target][res["kind"]] += 1
            if res.get("s") and res["s"] > slowest[0]:
                slowest = (res["s"], f"{model} {'; '.join(descs)}"[:120])
            max_rss = max(max_rss, res.get("rss_mb") or 0.0)
            if res["kind"] == "refused":
                refusals[res["sig"].replace(case_dir + os.sep, "")[:110]] += 1
            if res["kind"] not in ("ok", "refused"):
                e = by_sig.setdefault((res["kind"], res["sig"]), {"n": 0, "example": None})
                e["n"] += 1
                e["example"] = e["example"] or f"case {case}: {model} {'; '.join(descs)}"[:160]
            if args.progress and (case + 1) % args.progress == 0:
                print(f"  {case + 1} cases, {time.perf_counter() - t0:.0f} s: {dict(counts)}", flush=True)
    finally:
        w.close()
        shutil.rmtree(tmp, ignore_errors=True)
    return {"cases": args.cases, "seed": args.seed, "root": os.path.abspath(args.root), "timeout_s": args.timeout, "mem_cap_mb": args.mem_mb,
            "seconds": round(time.perf_counter() - t0, 1), "counts": dict(counts),
            "by_target": {k: dict(v) for k, v in sorted(by_target.items())}, "max_rss_mb": max_rss,
            "slowest": slowest, "load": os.getloadavg(), "refusals": refusals.most_common(),
            "signatures": [{"kind": k, "sig": s, **v} for (k, s), v in
                           sorted(by_sig.items(), key=lambda kv: (-kv[1]["n"], kv[0]))]}


KINDS = ("ok", "refused", "crash", "memory", "hang", "died")


def table(rep: dict, show_refused: int = 0) -> str:
    c = rep["counts"]
    bad = sum(c.get(k, 0) for k in KINDS[2:])
    lines = [f"{rep['cases']} cases, seed {rep['seed']}, {rep['seconds']} s, timeout {rep['timeout_s']} s, memory cap "
             f"{rep['mem_cap_mb']} MB above the worker, load average {rep['load'][0]:.1f}; code: {rep.get('root', REPO)}", "",
             "| file mutated | cases | " + " | ".join(KINDS) + " |", "|---|---:|" + "---:|" * len(KINDS)]
    for target, n in list(rep["by_target"].items()) + [("all", c)]:
        lines.append(f"| {TARGETS.get(target, target)} | {sum(n.values())} | " + " | ".join(str(n.get(k, 0)) for k in KINDS) + " |")
    lines += ["", f"{bad} bad outcomes in {len(rep['signatures'])} distinct signatures; worker peak RSS "
              f"{rep['max_rss_mb']} MB; slowest case {rep['slowest'][0]:.2f} s ({rep['slowest'][1]})."]
    if show_refused:
        lines += ["", f"The {show_refused} most frequent refusals (of {len(rep['refusals'])} distinct messages):", ""]
        lines += [f"    {n:5d}  {msg}" for msg, n in rep["refusals"][:show_refused]]
    if rep["signatures"]:
        lines += ["", "| outcome | cases | signature | first example |", "|---|---:|---|---|"]
        for s in rep["signatures"]:
            lines.append(f"| {s['kind']} | {s['n']} | {s['sig'].replace('|', '/')[:150]} | {s['example']} |")
    return "\n".join(lines)


def _row(label: str, rep: dict) -> str:
    c = rep["counts"]
    return (f"| {label} | {rep['cases']} | " + " | ".join(str(c.get(k, 0)) for k in KINDS)
            + f" | {len(rep['signatures'])} | {rep['seconds']:.0f} s | {rep['max_rss_mb']:.0f} MB |")


def compare(before: dict, after: dict) -> str:
    """The docs section's tables: older code against this code, this code's cases by file, and the
    older code's bad signatures."""
    lines = ["| code | cases | " + " | ".join(KINDS) + " | bad signatures | time | worker peak RSS |",
             "|---|---:|" + "---:|" * (len(KINDS) + 3), _row("before", before), _row("after", after), "",
             "After, by the file mutated:", "", "| file | cases | " + " | ".join(KINDS) + " |",
             "|---|---:|" + "---:|" * len(KINDS)]
    for target, n in after["by_target"].items():
        lines.append(f"| {TARGETS.get(target, target)} | {sum(n.values())} | "
                     + " | ".join(str(n.get(k, 0)) for k in KINDS) + " |")
    if before["signatures"]:
        lines += ["", "Before, the bad signatures:", "", "| outcome | cases | signature | first example |",
                  "|---|---:|---|---|"]
        for sg in before["signatures"]:
            lines.append(f"| {sg['kind']} | {sg['n']} | {sg['sig'].replace('|', '/')[:150]} | {sg['example']} |")
    if after["signatures"]:
        lines += ["", "After, the bad signatures:", "", "| outcome | cases | signature | first example |",
                  "|---|---:|---|---|"]
        for sg in after["signatures"]:
            lines.append(f"| {sg['kind']} | {sg['n']} | {sg['sig'].replace('|', '/')[:150]} | {sg['example']} |")
    return "\n".join(lines)


TARGETS = {"json": "metadata (.json)", "two files": "two files at once"}


def write_results(text: str, path: str) -> None:
    """The fuzz_models section of docs/results.md, right after the readers' fuzz section."""
    doc = open(path, encoding="utf-8").read() if os.path.exists(path) else ""
    section = f"{MARK_BEGIN}\n{text}\n{MARK_END}"
    if MARK_BEGIN in doc and MARK_END in doc:
        a, b = doc.index(MARK_BEGIN), doc.index(MARK_END) + len(MARK_END)
        doc = doc[:a] + section + doc[b:]
    elif "<!-- /fuzz_readers -->" in doc:
        at = doc.index("<!-- /fuzz_readers -->") + len("<!-- /fuzz_readers -->")
        doc = doc[:at] + "\n\n" + section + doc[at:]
    else:
        doc = doc.rstrip("\n") + "\n\n" + section + "\n"
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(doc)
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--timeout", type=float, default=30.0, help="seconds a case may take (a hang beyond)")
    ap.add_argument("--mem-mb", type=int, default=1024, help="memory cap above the worker's size (RLIMIT_AS)")
    ap.add_argument("--root", default=REPO, help="the scan_to_cad tree to fuzz (default: this one); the files "
                                                 "mutated are always this tree's onnx/")
    ap.add_argument("--json", help="write the full report here")
    ap.add_argument("--progress", type=int, default=0, help="print a line every N cases")
    ap.add_argument("--write", action="store_true", help="put the table in docs/results.md (fuzz_models)")
    ap.add_argument("--note", default="", help="text to put above the table with --write")
    ap.add_argument("--show-refused", type=int, default=0, help="print the N most frequent refusal messages")
    ap.add_argument("--report", help="show (and --write) a saved --json report instead of running")
    ap.add_argument("--before", help="a saved --json report of older code, shown first with --write")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(args.mem_mb, args.root)
        return 0
    if args.report:
        with open(args.report) as f:
            rep = json.load(f)
    else:
        rep = run(args)
    print(table(rep, args.show_refused))
    text = table(rep)
    if args.before:
        with open(args.before) as f:
            text = compare(json.load(f), rep)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rep, f, indent=1)
    if args.write:
        write_results((args.note + "\n\n" if args.note else "") + text, os.path.join(REPO, "docs", "results.md"))
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    sys.exit(main())
