"""Where the workers run: LocalEngine (worker processes on this machine) and RayEngine (Ray
actors on a cluster, or on a local Ray this command starts). Both offer the same calls to the
scheduler in run.py: slots, submit(slot, task), wait(timeout) -> [(slot, "row", row) |
(slot, "died", why)], restart(slot), close(); a worker that cannot start raises ScanToCADError."""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from multiprocessing.connection import wait as wait_ready

from ..addon.errors import ScanToCADError

STOP_GRACE_S = 10.0    # a stopped worker gets this long to remove its temporary files
# Declared per Ray worker: one worker's peak resident memory, 0.59 GB over 20 scans of 30k points
# and 0.57 GB on the bundled 220k-point room (tools/bench_batch.py), with headroom. Larger scans
# need more: --worker-memory.
WORKER_MEMORY_BYTES = 1024 ** 3


def _death(exitcode) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exited with status {exitcode}"


class LocalEngine:
    """`n` spawned worker processes (worker.serve), each with its own pipe, so the scan a dead
    worker was running is known; logs in log_dir/worker-<slot>.log."""

    def __init__(self, n: int, config: dict, log_dir: str, serve=None):
        from . import worker

        self.ctx = mp.get_context("spawn")
        self.config, self.log_dir, self.serve = config, log_dir, serve or worker.serve  # serve: shards.serve too
        os.makedirs(log_dir, exist_ok=True)
        self.procs: dict[int, tuple] = {}
        self.startups: list[float] = []  # each worker's own start-up s (bpy, open3d, models), in ready order
        self.started_at = time.perf_counter()
        self.ready_after: list[float] = []  # s from the engine's start to each "ready"
        self.startup_cpu: list[float | None] = []  # each worker's start-up CPU s
        self.slots = list(range(n))
        for slot in self.slots:
            self._start(slot)

    def _start(self, slot: int) -> None:
        parent, child = self.ctx.Pipe()
        log = os.path.join(self.log_dir, f"worker-{slot}.log")
        p = self.ctx.Process(target=self.serve, args=(child, self.config, log), daemon=True,
                             name=f"scan_to_cad batch worker {slot}")
        p.start()
        child.close()
        self.procs[slot] = (p, parent)

    def submit(self, slot: int, task: dict) -> None:
        try:
            self.procs[slot][1].send(task)
        except OSError:
            pass  # it died: wait() reports it

    def wait(self, timeout: float) -> list[tuple]:
        by_handle = {}
        for slot, (p, conn) in self.procs.items():
            by_handle[conn] = slot
            by_handle[p.sentinel] = slot
        events, seen = [], set()
        for h in wait_ready(list(by_handle), timeout):
            slot = by_handle[h]
            if slot in seen:
                continue
            seen.add(slot)
            p, conn = self.procs[slot]
            while True:
                try:
                    if not conn.poll():
                        break
                    msg = conn.recv()
                except (EOFError, OSError):
                    break
                if msg[0] == "fatal":
                    raise ScanToCADError(msg[1])
                if msg[0] == "ready":
                    self.startups.append(msg[2])
                    self.startup_cpu.append(msg[3] if len(msg) > 3 else None)
                    self.ready_after.append(time.perf_counter() - self.started_at)
                else:
                    events.append((slot, "row", msg[1]))
            if not p.is_alive() and not any(e[0] == slot for e in events):
                p.join(1)
                events.append((slot, "died", f"its worker process {p.pid} {_death(p.exitcode)}; "
                                             f"see {os.path.join(self.log_dir, f'worker-{slot}.log')}"))
        return events

    def restart(self, slot: int) -> None:
        p, conn = self.procs[slot]
        conn.close()
        if p.is_alive():
            p.kill()
        p.join(STOP_GRACE_S)
        self._start(slot)

    def close(self, stop: bool = False) -> None:
        """Let the workers finish (or with stop, SIGTERM them: they remove their temporary files)."""
        for p, conn in self.procs.values():
            try:
                if stop:
                    p.terminate()
                else:
                    conn.send(None)
            except OSError:
                pass
        for p, conn in self.procs.values():
            p.join(STOP_GRACE_S)
            if p.is_alive():
                p.kill()
                p.join()
            conn.close()
        self.procs.clear()


class RayWorker:
    """The batch worker as a Ray actor (declared with its CPUs and memory in RayEngine)."""

    def __init__(self, config: dict):
        from . import worker

        self.worker = worker.Worker(config)

    def ready(self) -> tuple[int, float, float]:
        return os.getpid(), self.worker.startup_s, self.worker.startup_cpu_s

    def run(self, task: dict) -> dict:
        return self.worker.run(task)


class RayEngine:
    """`n` actors (at most `cap`; None: one per `cpus` CPUs of the cluster) on the Ray cluster at
    `address` ("auto" or host:port), or on a local Ray started here with n x cpus CPUs when address
    is None (and shut down at close)."""

    def __init__(self, n: int | None, config: dict, address: str | None, cpus: int, memory: int, cap: int,
                 worker_class=None):
        import ray

        from . import worker

        self.ray = ray
        self.started = address is None
        try:
            if self.started:
                n = min(n, cap)
                # "local": a new instance even where a cluster runs; its workers at nice 0 as the local engine's
                # (Ray's default 15 starved them on a shared machine: rooms at 0.71x of one worker)
                ray.init(address="local", num_cpus=n * cpus, include_dashboard=False, log_to_driver=False,
                         configure_logging=False, _system_config={"worker_niceness": 0})
            else:
                ray.init(address=address, log_to_driver=False, configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = f"reach the Ray cluster at '{address}'" if address else "start a local Ray"
            raise ScanToCADError(f"Cannot {where}: {worker.one_line(exc)}") from exc
        self.actor = ray.remote(num_cpus=cpus, memory=memory, max_restarts=0,
                                runtime_env={"env_vars": worker.thread_env(cpus)})(worker_class or RayWorker)
        if n is None:
            n = max(1, int(ray.cluster_resources().get("CPU", cpus)) // cpus)
        n = min(n, cap)
        self.config = config
        self.slots = list(range(n))
        self.started_at = time.perf_counter()
        self.actors = {slot: self.actor.remote(config) for slot in self.slots}
        self.refs: dict = {}
        self.startups: list[float] = []
        self.ready_after: list[float] = []
        self.startup_cpu: list[float | None] = []
        try:
            for _pid, s, *cpu in ray.get([a.ready.remote() for a in self.actors.values()]):
                self.startups.append(s)
                self.startup_cpu.append(cpu[0] if cpu else None)
                self.ready_after.append(time.perf_counter() - self.started_at)  # all at once: ray.get waits for all
        except ray.exceptions.RayActorError as exc:
            self.close(stop=True)
            raise ScanToCADError(f"A batch worker could not start: {worker.one_line(exc)}") from None

    def submit(self, slot: int, task: dict) -> None:
        self.refs[self.actors[slot].run.remote(task)] = slot

    def wait(self, timeout: float) -> list[tuple]:
        if not self.refs:
            return []
        ready, _ = self.ray.wait(list(self.refs), num_returns=1, timeout=timeout)
        events = []
        for ref in ready:
            slot = self.refs.pop(ref)
            try:
                events.append((slot, "row", self.ray.get(ref)))
            except self.ray.exceptions.RayActorError as exc:
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                events.append((slot, "died", f"its Ray actor died: {first}"))
        return events

    def restart(self, slot: int) -> None:
        self.ray.kill(self.actors[slot], no_restart=True)
        self.actors[slot] = self.actor.remote(self.config)

    def close(self, stop: bool = False) -> None:
        for a in self.actors.values():
            try:
                self.ray.kill(a, no_restart=True)
            except Exception:  # noqa: BLE001 - already gone
                pass
        self.actors.clear()
        if self.started:
            self.ray.shutdown()
