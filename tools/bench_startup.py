"""Start-up of the command line: seconds from process start to the first stage line of
``python -m scan_to_cad reconstruct samples/room.ply`` (issue 28's target: 2 s).

    .venv/bin/python -m scan_to_cad.tools.bench_startup --runs 5 [--baseline REV ...] [--profile] [--markdown]

--baseline REV: the same command from the code of git revision REV (git archive into a
temporary folder, found first on the path), run alternately with this tree's (copied the
same way; ABBA order,
one untimed run of each first: its .pyc files and the disk cache), so both see the same load;
the medians and the median paired difference are printed. --profile: where the time before
the first stage goes: one run under ``-X importtime`` (the imports before the first stage
line, the largest named), and one run of the steps reconstruct_to_files takes before it,
timed in order (import bpy, the argument parser, the models, the factory reset, the scene
properties). --markdown writes the docs/results.md section bench_startup.
"""
from __future__ import annotations

import argparse
import os
import resource
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SAMPLE = os.path.join(ROOT, "samples", "room.ply")
TARGET_S = 2.0
SECTION = "bench_startup"

#: The steps reconstruct_to_files takes before its first stage line, in its order (--profile).
PHASES = r"""
import sys, time
t, c = [time.perf_counter()], [time.process_time()]
import bpy  # noqa: F401
t.append(time.perf_counter()); c.append(time.process_time())
from scan_to_cad import cli
cli.build_parser()
from scan_to_cad.operators import files_job, jobs, properties
from scan_to_cad.addon.reconstruct.settings import ReconstructSettings
t.append(time.perf_counter()); c.append(time.process_time())
jobs.find_models(ReconstructSettings().model, None)
t.append(time.perf_counter()); c.append(time.process_time())
files_job.reset_blender()
t.append(time.perf_counter()); c.append(time.process_time())
properties.ensure_properties()
t.append(time.perf_counter()); c.append(time.process_time())
print("PHASES " + " ".join(f"{b - a:.4f}" for a, b in zip(t, t[1:])), flush=True)
print("CPU " + " ".join(f"{b - a:.4f}" for a, b in zip(c, c[1:])), flush=True)
"""
PHASE_NAMES = ("import bpy", "our modules and the parser", "the models (find_models)",
               "factory reset (reset_blender)", "scene properties")


def command(out: str) -> list[str]:
    return [sys.executable, "-m", "scan_to_cad", "reconstruct", SAMPLE, "-o", out]


def first_stage_seconds(out: str, env: dict | None = None, cwd: str | None = None,
                        flags: tuple[str, ...] = ()) -> tuple[float, list[str], float]:
    """Run the command and return (seconds to its first progress line, the lines before it,
    the CPU seconds it used: user + system, stopped at that line); the run is stopped there.
    flags: interpreter options (stderr joins stdout with them)."""
    cmd = command(out)
    cmd[1:1] = list(flags)
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT if flags else subprocess.DEVNULL,
                         text=True, bufsize=1, env=env, cwd=cwd)
    before: list[str] = []
    wall = None
    try:
        for line in p.stdout:
            if line.startswith("["):
                wall = time.perf_counter() - t0
                break
            before.append(line)
    finally:
        p.send_signal(signal.SIGSTOP)  # no more CPU once the line is read; then stopped for good
        p.kill()
        p.wait()
    if wall is None:
        raise SystemExit(f"no stage line; exit {p.returncode}: {''.join(before[-5:])}")
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, before, (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)


def baseline_tree(rev: str, tmp: str) -> str:
    """A folder holding scan_to_cad/ as of git revision rev (to put first on the path)."""
    top = os.path.join(tmp, "baseline")
    dest = os.path.join(top, "scan_to_cad")
    os.makedirs(dest)
    archive = subprocess.run(["git", "-C", ROOT, "archive", rev], capture_output=True, check=False)
    if archive.returncode:
        raise SystemExit(f"git archive {rev}: {archive.stderr.decode(errors='replace').strip()}")
    subprocess.run(["tar", "-x", "-C", dest], input=archive.stdout, check=True)
    return top


def tree_copy(tmp: str) -> str:
    """A folder holding scan_to_cad/ as this working tree has it (tracked and not ignored
    files, changes included): the new side runs from a copy too, so both sides are found
    the same way (from the repository itself, the old copy measured 0.17 s more CPU than
    the same code run in place)."""
    top = os.path.join(tmp, "tree")
    dest = os.path.join(top, "scan_to_cad")
    os.makedirs(dest)
    names = subprocess.run(["git", "-C", ROOT, "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                           capture_output=True, check=True).stdout.split(b"\0")
    for name in filter(None, names):
        src = os.path.join(ROOT, os.fsdecode(name))
        if os.path.isfile(src):
            os.makedirs(os.path.dirname(os.path.join(dest, os.fsdecode(name))), exist_ok=True)
            shutil.copy2(src, os.path.join(dest, os.fsdecode(name)))
    return top


def paired(runs: int, tmp: str, revs: list[str]) -> dict:
    """This tree's and each rev's start-up in turn (the order rotated and reversed from run to
    run), after one untimed run of each; all from copies put first on the path. rev "." is
    this tree again (a second copy: how far two runs of the same code differ)."""
    out = os.path.join(tmp, "x.blend")
    run = {}
    for k in ["new"] + revs:
        top = tree_copy(os.path.join(tmp, f"side{len(run)}")) if k in ("new", ".") else \
            baseline_tree(k, os.path.join(tmp, f"side{len(run)}"))
        env = dict(os.environ, PYTHONPATH=top + os.pathsep + os.environ.get("PYTHONPATH", ""))
        run[k] = (lambda env=env, top=top: first_stage_seconds(out, env, cwd=top))
    for k in run:
        run[k]()
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in run}
    keys = list(run)
    for i in range(runs):
        order = keys[i % len(keys):] + keys[:i % len(keys)]
        for k in (order if i % 2 == 0 else order[::-1]):
            wall, _, cpu = run[k]()
            times[k].append((wall, cpu))
    return times


def import_profile(tmp: str) -> tuple[float, list[tuple[float, str]]]:
    """(seconds of the top-level imports before the first stage line, the largest (s, module))."""
    _, lines, _ = first_stage_seconds(os.path.join(tmp, "x.blend"), flags=("-X", "importtime"))
    top = []
    for ln in lines:
        if ln.startswith("import time:") and ln.count("|") == 2:
            _, cumulative, name = ln.split("|")
            if name.strip() and not name.startswith("  ") and cumulative.strip().isdigit():
                top.append((int(cumulative) / 1e6, name.strip()))
    return sum(s for s, _ in top), sorted(top, reverse=True)[:8]


def phase_times() -> tuple[list[float], list[float]]:
    """(wall s, CPU s) of each of PHASES' steps, in one fresh process."""
    p = subprocess.run([sys.executable, "-c", PHASES], capture_output=True, text=True, check=False)
    found = {ln.split()[0]: [float(v) for v in ln.split()[1:]] for ln in p.stdout.splitlines()
             if ln.startswith(("PHASES ", "CPU "))}
    if len(found) != 2:
        raise SystemExit(f"the phases did not run: {p.stderr[-500:]}")
    return found["PHASES"], found["CPU"]


def _commit() -> str:
    head = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                          check=False).stdout.strip()
    dirty = subprocess.run(["git", "-C", ROOT, "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True, check=False).stdout.strip()
    return head + (" + uncommitted changes" if dirty else "")


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--baseline", metavar="REV", action="append", default=[],
                    help="also time git revision REV, in turn with this tree (repeatable; '.': this tree again)")
    ap.add_argument("--profile", action="store_true", help="also where the time goes (module docstring)")
    ap.add_argument("--markdown", action="store_true", help="write the docs/results.md section")
    a = ap.parse_args(argv)
    from scan_to_cad.tools.results_doc import machine_info, speed_note

    load0, speed0 = os.getloadavg()[0], speed_note()
    print(f"# {machine_info()}, load {load0:.1f}, {speed0}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        if a.baseline:
            times = paired(a.runs, tmp, a.baseline)
        else:
            times = {"new": [first_stage_seconds(os.path.join(tmp, "x.blend"))[::2] for _ in range(a.runs)]}
        imports = import_profile(tmp) if a.profile else None
        phases = phase_times() if a.profile else None
    load1, speed1 = os.getloadavg()[0], speed_note()
    med = {k: statistics.median(w for w, _ in v) for k, v in times.items()}
    cpu = {k: statistics.median(c for _, c in v) for k, v in times.items()}

    def runs(k: str) -> str:
        return ", ".join(f"{w:.2f}" for w, _ in times[k]) + f" s; median {med[k]:.2f} s (CPU: median {cpu[k]:.2f} s)"

    lines = [f"this tree ({_commit()}): {runs('new')}"]
    for rev in a.baseline:
        diff = statistics.median(o[0] - n[0] for o, n in zip(times[rev], times["new"]))
        dcpu = statistics.median(o[1] - n[1] for o, n in zip(times[rev], times["new"]))
        name = "this tree again (a second copy)" if rev == "." else rev
        lines.append(f"{name}: {runs(rev)}; median paired difference (it - this tree) {diff:+.3f} s, "
                     f"CPU {dcpu:+.3f} s")
    lines.append(f"load {load0:.1f} before, {load1:.1f} after; {speed1} after")
    where = []
    if imports:
        total, top = imports
        where.append(f"imports before the first stage (-X importtime, top level): {total:.2f} s; largest: "
                     + ", ".join(f"{n} {s:.3f}" for s, n in top))
    if phases:
        wall, cpu_s = phases
        where.append("steps before the first stage, in order (wall / CPU s): "
                     + ", ".join(f"{n} {w:.3f} / {c:.3f}" for n, w, c in zip(PHASE_NAMES, wall, cpu_s))
                     + f"; sum {sum(wall):.2f} / {sum(cpu_s):.2f}")
    print("\n".join(lines + where))
    if a.markdown:
        from scan_to_cad.tools.results_doc import update_section

        met = "**met**" if med["new"] <= TARGET_S else "**missed**"
        cmd = ".venv/bin/python -m scan_to_cad.tools.bench_startup " + " ".join(
            shlex.quote(x) for x in argv if x != "--markdown")
        body = ["## Start-up (issue 28)", "",
                f"Process start to the first stage line of `python -m scan_to_cad reconstruct samples/room.ply` "
                f"(`{cmd}`, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {machine_info()}; load "
                f"{load0:.1f} before; {speed0} before). Target {TARGET_S:g} s: {met} "
                f"(median {med['new']:.2f} s).", ""] + [f"- {ln}" for ln in lines]
        if where:
            body += ["", "Where it goes (one run of each, right after):", ""] + [f"- {ln}" for ln in where]
        print(f"wrote {update_section(SECTION, chr(10).join(body))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
