"""SIGINT / SIGTERM at random moments of a reconstruct with all outputs (issue 32's target).

    .venv/bin/python -m scan_to_cad.tools.interrupt_check --trials 20 --seed 0

Each trial starts ``python -m scan_to_cad reconstruct`` on samples/room.ply writing .blend,
.glb, .json and .png over a previous set of outputs, sends SIGINT or SIGTERM (alternately) after a
seeded random delay within the length of an uninterrupted run, and checks: exit 130 / 143 (or 0
when the run finished first), one line on stderr and no traceback, the previous outputs
byte-identical or all four new and complete, and no temporary file left in the folder.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCAN = os.path.join(ROOT, "samples", "room.ply")
NAMES = ("room.blend", "room.glb", "room.json", "room.png")


def command(out: str) -> list[str]:
    o = lambda n: os.path.join(out, n)  # noqa: E731
    return [sys.executable, "-m", "scan_to_cad", "reconstruct", SCAN, "-o", o("room.blend"), "--glb", o("room.glb"),
            "--report", o("room.json"), "--render", o("room.png"), "--render-size", "64", "48", "--no-refine"]


def default_signals() -> None:
    """In the child: Ctrl-C as in a terminal, also when this check runs as a background job
    (which ignores SIGINT, and the command keeps an ignored SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def digests(folder: str) -> dict[str, str]:
    return {n: hashlib.sha256(open(os.path.join(folder, n), "rb").read()).hexdigest()
            for n in NAMES if os.path.isfile(os.path.join(folder, n))}


def complete(folder: str) -> bool:
    """All four outputs present and whole: the .blend opens in Blender, the .json parses, the
    .glb's length field matches, the .png ends with its IEND chunk."""
    import bpy

    try:
        with open(os.path.join(folder, "room.glb"), "rb") as fh:
            glb = fh.read()
        with open(os.path.join(folder, "room.png"), "rb") as fh:
            png = fh.read()
        json.load(open(os.path.join(folder, "room.json"), encoding="utf-8"))
        bpy.ops.wm.open_mainfile(filepath=os.path.join(folder, "room.blend"), load_ui=False)
    except (OSError, ValueError, RuntimeError):
        return False
    finally:
        bpy.ops.wm.read_factory_settings(use_empty=True)
    glb_len = int.from_bytes(glb[8:12], "little") if len(glb) >= 12 else -1
    return (glb[:4] == b"glTF" and glb_len == len(glb) and png.startswith(b"\x89PNG")
            and png.endswith(b"IEND\xaeB`\x82"))


def run_trials(trials: int = 20, seed: int = 0, env=None) -> dict:
    rng = random.Random(seed)
    env = dict(os.environ if env is None else env)
    work = tempfile.mkdtemp(prefix="s2c_interrupt_")
    try:
        base = os.path.join(work, "base")
        os.makedirs(base)
        t0 = time.perf_counter()
        r = subprocess.run(command(base), capture_output=True, text=True, env=env, timeout=600)
        length = time.perf_counter() - t0
        if r.returncode != 0 or not complete(base):
            raise SystemExit(f"the uninterrupted run failed (exit {r.returncode}): {r.stderr[-2000:]}")
        before = digests(base)
        rows = []
        for k in range(trials):
            sig = signal.SIGINT if k % 2 == 0 else signal.SIGTERM
            delay = rng.uniform(0.0, length)
            out = os.path.join(work, f"t{k}")
            shutil.copytree(base, out)
            p = subprocess.Popen(command(out), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
                                 preexec_fn=default_signals)
            time.sleep(delay)
            finished_first = p.poll() is not None
            p.send_signal(sig)
            _, err = p.communicate(timeout=600)
            now = digests(out)
            lines = [ln for ln in err.strip().splitlines() if ln.strip()]
            want = {signal.SIGINT: 130, signal.SIGTERM: 143}[sig]
            leftovers = sorted(n for n in os.listdir(out) if n not in NAMES)
            if p.returncode == want:
                state = "previous" if now == before else ("new" if complete(out) and len(now) == 4 else "MIXED")
                one_line = len(lines) >= 1 and lines[-1].startswith("error: ") and "Traceback" not in err
            else:
                state = "finished" if p.returncode == 0 and finished_first and complete(out) else \
                    ("IGNORED" if p.returncode == 0 else f"EXIT {p.returncode}")
                one_line = "Traceback" not in err
            ok = state in ("previous", "new", "finished") and one_line and not leftovers
            rows.append(dict(trial=k, signal=sig.name, delay_s=round(delay, 2), exit=p.returncode, state=state,
                             last_line=lines[-1] if lines else "", leftovers=leftovers, ok=ok))
        return dict(length_s=round(length, 2), rows=rows, ok=sum(r["ok"] for r in rows), trials=trials)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    t = time.perf_counter()
    sum(i * i for i in range(2_000_000))
    probe = time.perf_counter() - t
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f},"
          f" speed probe {probe:.3f} s", flush=True)
    res = run_trials(a.trials, a.seed)
    print(f"uninterrupted run: {res['length_s']} s")
    for r in res["rows"]:
        print(f"  {r['trial']:2d} {r['signal']:7s} at {r['delay_s']:5.2f} s -> exit {r['exit']:3d}  {r['state']:8s}"
              f" {'ok ' if r['ok'] else 'BAD'} {r['last_line'][:70]}{'  left: ' + str(r['leftovers']) if r['leftovers'] else ''}")
    print(f"{res['ok']}/{res['trials']} trials kept the promise")
    return 0 if res["ok"] == res["trials"] else 1


if __name__ == "__main__":
    sys.exit(main())
