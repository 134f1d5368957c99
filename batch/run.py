"""One batch: plan the scans (--resume keeps the done ones), run them on an engine, write the
index after every finished scan, retry once the scan of a worker that died, and stop cleanly at
Ctrl-C / SIGTERM. Exit status: 0 all done, 1 any failed, 2 a usage error, 130 / 143 interrupted."""
from __future__ import annotations

import os
import sys
import time
from collections import deque
from dataclasses import dataclass, field

from ..addon.errors import ScanToCADError
from . import index
from .inputs import Scan

EXIT_OK, EXIT_FAILED = 0, 1
WAIT_S = 0.5  # the scheduler's poll, so the progress bar's clock moves


@dataclass
class BatchOptions:
    inputs: list[str]
    out_dir: str
    workers: int | None = None
    engine: str = "local"
    address: str | None = None
    resume: bool = False
    glb: bool = False
    render: bool = False
    render_size: tuple[int, int] = (960, 720)
    unit: str = "m"
    settings: dict = field(default_factory=dict)  # NAME -> VALUE text (--setting)
    model_files: list[str] | None = None
    cpus_per_worker: int | None = None  # None: this machine's CPUs / local workers (1 per Ray worker at --address)
    worker_memory: int | None = None  # bytes declared per Ray worker


@dataclass
class Plan:
    scans: list[Scan]
    rows: dict[str, dict]     # name -> current row
    todo: list[Scan]
    kept: int                 # done rows kept by --resume
    header: dict


def plan_batch(opt: BatchOptions) -> Plan:
    """Check everything the parent can check (settings, inputs, output folder) and decide what runs."""
    from ..addon.reconstruct.settings import ReconstructSettings, override_settings
    from .inputs import collect_scans

    settings = override_settings(ReconstructSettings(), opt.settings)
    settings.validate()
    out_dir = os.path.abspath(opt.out_dir)
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ScanToCADError(f"The output folder '{out_dir}' is a file.")
    scans = collect_scans(opt.inputs)
    options = {"unit": opt.unit, "glb": opt.glb, "render": opt.render,
               "render_size": list(opt.render_size) if opt.render else None}
    shash = index.settings_hash(settings, options)
    old = index.load_index(out_dir) if opt.resume else {}
    rows, todo, kept = {}, [], 0
    for s in scans:
        if index.resumable(old.get(s.name), s, shash, out_dir):
            rows[s.name] = {**old[s.name], "input": s.path}
            kept += 1
            continue
        rows[s.name] = index.pending_row(s, shash)
        if s.error:
            rows[s.name].update(status="failed", message=s.error)
        else:
            todo.append(s)
    header = {"settings_hash": shash, "settings": opt.settings, "options": options, "engine": opt.engine}
    return Plan(scans, rows, todo, kept, header)


def machine_cpus() -> int:
    """The CPUs this process may run on (its affinity: a container's or taskset's share)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def worker_cpus(opt: BatchOptions, n: int | None) -> int:
    """Each worker's CPUs, also its libraries' thread counts: --cpus-per-worker, by default this
    machine's CPUs shared among its n workers (1 per worker of a Ray cluster at --address), so
    that n workers never run more threads than there are cores."""
    if opt.cpus_per_worker:
        return opt.cpus_per_worker
    if n is None or (opt.engine == "ray" and opt.address):
        return 1
    return max(1, machine_cpus() // n)


def _worker_config(opt: BatchOptions, out_dir: str, cpus: int) -> dict:
    return {"settings": dict(opt.settings), "unit": opt.unit, "glb": opt.glb, "render": opt.render,
            "render_size": list(opt.render_size), "model_files": opt.model_files, "out_dir": out_dir,
            "cpus": cpus}


def make_engine(opt: BatchOptions, n_scans: int, out_dir: str):
    """The engine with its workers: --workers of them (default: one per CPU of this machine, or
    of the Ray cluster at --address), never more than there are scans."""
    from . import engines

    n = opt.workers or (None if opt.engine == "ray" and opt.address else machine_cpus())
    n = min(n, n_scans) if n else None
    cpus = worker_cpus(opt, n)
    config = _worker_config(opt, out_dir, cpus)
    if opt.engine == "ray":
        memory = opt.worker_memory or engines.WORKER_MEMORY_BYTES
        return engines.RayEngine(n, config, opt.address, cpus, memory, cap=n_scans)
    return engines.LocalEngine(n, config, os.path.join(out_dir, "logs"))


def _finished_line(k: int, total: int, row: dict) -> str:
    sec = row.get("seconds", {}).get("total", 0.0)
    if row["status"] != "done":
        return f"[{k}/{total}] failed {row['name']} ({sec:.1f} s): {row['message']}"
    classes = ", ".join(f"{c} x{n}" for c, n in sorted(row["classes"].items())) or "no objects"
    retry = f", after {row['attempts'] - 1} retry" if row["attempts"] > 1 else ""
    return f"[{k}/{total}] done {row['name']}: {classes}, {row['unidentified']} unidentified ({sec:.1f} s{retry})"


class Scheduler:
    """Hands the scans to the engine's slots; a scan whose worker died is retried once, first,
    on that slot's fresh worker; the index is written after every finished scan."""

    def __init__(self, engine, plan: Plan, out_dir: str, echo):
        self.engine, self.plan, self.out_dir, self.echo = engine, plan, out_dir, echo
        # In input order: largest file first gained nothing, as a file's bytes do not tell its seconds
        # (tools/bench_batch.py's schedule line; docs/batch.md)
        self.queue = deque(plan.todo)
        self.index_s = 0.0  # time spent rewriting the index
        self.first_scans: dict[int, str] = {}  # worker pid -> its first scan's name (what start-up left to it)
        self.in_flight: dict[int, Scan] = {}
        self.attempts: dict[str, int] = {}
        self.finished = 0

    def write(self) -> None:
        t0 = time.perf_counter()
        index.write_index(self.out_dir, [self.plan.rows[s.name] for s in self.plan.scans], self.plan.header)
        self.index_s += time.perf_counter() - t0

    def _give(self, slot: int) -> None:
        if self.queue and slot not in self.in_flight:
            scan = self.queue.popleft()
            self.attempts[scan.name] = self.attempts.get(scan.name, 0) + 1
            self.in_flight[slot] = scan
            self.engine.submit(slot, {"name": scan.name, "path": scan.path})

    def _record(self, scan: Scan, result: dict) -> dict:
        row = self.plan.rows[scan.name]
        row.update(result, attempts=self.attempts[scan.name])
        return row

    def run(self) -> None:
        for slot in self.engine.slots:
            self._give(slot)
        while self.in_flight:
            finished = []
            for slot, kind, payload in self.engine.wait(WAIT_S):
                scan = self.in_flight.pop(slot, None)
                if kind == "died":
                    self.engine.restart(slot)
                    if scan is not None and self.attempts[scan.name] < 2:
                        self.queue.appendleft(scan)
                    elif scan is not None:
                        why = f"The worker died twice on this scan: {payload}."
                        finished.append(self._record(scan, {"status": "failed", "message": why}))
                elif scan is not None:
                    self.first_scans.setdefault(payload.get("worker"), scan.name)
                    finished.append(self._record(scan, payload))
                self._give(slot)  # its next scan before the index: the rewrite (fsyncs, 50-120 ms) need not idle it
            if finished:
                self.write()  # before the lines: a line printed is a row in the index
                for row in finished:
                    self.finished += 1
                    self.echo(_finished_line(self.finished, len(self.plan.todo), row), row)


def _run_timings(engine, sched: Scheduler, plan_s: float, until_close_s: float, close_s: float) -> dict:
    """index.json's "run": where this run's wall time went (this run's only: --resume replaces it)."""
    r = lambda v: round(v, 3)  # noqa: E731
    return {"workers": len(engine.slots), "cpus_per_worker": engine.config["cpus"],
            "first_scans": list(sched.first_scans.values()),
            "seconds": {"plan": r(plan_s), "workers_ready": [r(v) for v in engine.ready_after],
                        "worker_startup": [r(v) for v in engine.startups],
                        "worker_startup_cpu": [r(v) for v in engine.startup_cpu if v is not None],
                        "index_writes": r(sched.index_s),
                        "until_last_scan": r(until_close_s), "close": r(close_s)}}


def run_batch(opt: BatchOptions, out=sys.stdout) -> int:
    """The whole batch; returns the exit status (raises ScanToCADError for a usage error,
    KeyboardInterrupt / interrupts.Terminated after the index was made consistent)."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    out_dir = os.path.abspath(opt.out_dir)
    plan = plan_batch(opt)
    if plan.kept:
        print(f"Resuming: {plan.kept} scan(s) done before are kept, {len(plan.todo)} to run", file=out, flush=True)
    sched, n = None, 0
    bar = tqdm(total=len(plan.todo), unit="scan", file=sys.stderr, disable=None, dynamic_ncols=True)

    def echo(line: str, row: dict) -> None:
        bar.update(1)
        bar.write(line, file=out)

    try:
        os.makedirs(out_dir, exist_ok=True)
        sched = Scheduler(None, plan, out_dir, echo)
        sched.write()
        if plan.todo:
            t_plan = time.perf_counter() - t0
            engine = make_engine(opt, len(plan.todo), out_dir)
            n = len(engine.slots)
            sched.engine = engine
            try:
                sched.run()
            except BaseException:
                engine.close(stop=True)
                raise
            t_close = time.perf_counter()
            engine.close()
            plan.header["run"] = _run_timings(engine, sched, t_plan, t_close - t0, time.perf_counter() - t_close)
            sched.write()
    except KeyboardInterrupt:
        if sched is not None:
            sched.write()  # again: a signal during a write left the previous index
        raise
    finally:
        bar.close()
    c = index.counts([plan.rows[s.name] for s in plan.scans])
    kept = f" ({plan.kept} kept from before)" if plan.kept else ""
    print(f"Batch of {len(plan.scans)}: {c['done']} done{kept}, {c['failed']} failed, {c['skipped']} skipped "
          f"in {time.perf_counter() - t0:.1f} s with {n} {opt.engine} worker(s); "
          f"{os.path.join(out_dir, 'index.html')}", file=out, flush=True)
    return EXIT_OK if c["failed"] == 0 and c["skipped"] == 0 else EXIT_FAILED
