"""`generate` and `rooms` over the batch engines (issue 29, docs/batch.md "Data generation"):
their seeds sharded over worker processes (engines.LocalEngine, rooms only: generate has its own
pool) or Ray actors (engines.RayEngine), each loading Blender and the templates once and running
the generators' own unit of work (addon.datagen._worker_shard: one shard; addon.rooms.write_room:
one room), so the files have the bytes of one worker. A worker that dies is replaced and its
seed given again once; the parent never loads Blender."""
from __future__ import annotations

import os
import resource
import time
from collections import deque
from dataclasses import dataclass
from typing import Iterator, Sequence

from ..addon.errors import ScanToCADError

# templates.evaluate_factory(2) spelt without importing operators (bpy) in the parent
FACTORY = f"{__name__.rsplit('.', 2)[0]}.operators.templates:Evaluator"
WAIT_S = 0.5  # the scheduler's poll, so Ctrl-C is seen between results


@dataclass
class EngineOptions:
    engine: str = "local"        # "local" or "ray"
    workers: int = 1
    address: str | None = None   # Ray cluster ("auto", HEAD:PORT); None: a local Ray for this run
    cpus_per_worker: int = 1


class SeedWorker:
    """One worker (a local process through serve, or a Ray actor): the template evaluator built
    once by datagen._worker_init; run(task) -> {"result", "peak_memory_mb"} or {"error"}."""

    def __init__(self, config: dict):
        from ..addon import datagen

        t0 = time.perf_counter()
        datagen._worker_init(config["factory"], config["registry"])
        if "error" in datagen._WORKER:
            raise ScanToCADError(datagen._WORKER["error"])
        self.startup_s = time.perf_counter() - t0

    def ready(self) -> tuple[int, float]:
        return os.getpid(), self.startup_s

    def run(self, task: dict) -> dict:
        from ..addon import datagen
        from ..addon.rooms.files import write_room
        from .worker import one_line

        try:
            if task["kind"] == "shard":
                result = datagen._worker_shard(task["args"])
            else:
                result = write_room(task["seed"], task["out_dir"], datagen._WORKER["evaluate"], **task["kwargs"])
        except Exception as exc:  # noqa: BLE001 - the parent stops the run with it
            return {"error": one_line(exc)}
        return {"result": result, "peak_memory_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)}


def serve(conn, config: dict, log_path: str) -> None:
    """A local worker process (engines.LocalEngine(serve=serve)): worker.serve with a SeedWorker."""
    from . import worker

    worker.serve(conn, config, log_path, make=SeedWorker, what="A data generation worker")


def seed_engine(opt: EngineOptions, n_tasks: int, log_dir: str):
    """The engine with its workers for this run (never more than there are tasks)."""
    from ..addon import interrupts
    from ..addon.registry import load_registry
    from . import engines

    config = {"factory": FACTORY, "registry": load_registry().path, "cpus": opt.cpus_per_worker}
    n = max(1, min(opt.workers, n_tasks))
    if opt.engine != "ray":
        return engines.LocalEngine(n, config, log_dir, serve=serve)
    try:
        import ray  # noqa: F401 - a dependency of the batch command, not of the extension
    except ImportError:
        raise ScanToCADError("--engine ray needs the ray package (./scripts/setup.sh installs it).") from None
    engine = engines.RayEngine(n, config, opt.address, opt.cpus_per_worker, engines.WORKER_MEMORY_BYTES,
                               cap=n_tasks, worker_class=SeedWorker)
    interrupts.reinstall()  # ray.init replaced the SIGTERM handler
    return engine


def run_tasks(engine, tasks: Sequence[dict], what) -> Iterator[tuple[dict, dict]]:
    """Each task on the engine's slots -> (task, its reply) as each finishes. A worker that dies
    is replaced and its task given first to the fresh one; a second death, or a task's error,
    stops the run (ScanToCADError)."""
    queue, in_flight, attempts = deque(tasks), {}, {}

    def give(slot: int) -> None:
        if queue and slot not in in_flight:
            task = queue.popleft()
            attempts[id(task)] = attempts.get(id(task), 0) + 1
            in_flight[slot] = task
            engine.submit(slot, task)

    for slot in engine.slots:
        give(slot)
    while in_flight:
        for slot, kind, payload in engine.wait(WAIT_S):
            task = in_flight.pop(slot, None)
            if kind == "died":
                engine.restart(slot)
                if task is not None and attempts[id(task)] >= 2:
                    raise ScanToCADError(f"The worker died twice on {what(task)}: {payload}.")
                if task is not None:
                    queue.appendleft(task)
            elif task is not None:
                if "error" in payload:
                    raise ScanToCADError(f"{what(task)}: {payload['error']}")
                yield task, payload
            give(slot)


def _remove_temporaries(finals: Sequence[str]) -> None:
    """The hidden temporary files (addon.outputs) of these outputs: their writers were stopped."""
    from ..addon import outputs

    for final in finals:
        folder, name = os.path.split(final)
        try:
            entries = os.listdir(folder)
        except OSError:
            return
        for entry in entries:
            m = outputs._TEMP.match(entry)
            if m and m["name"] == name:
                try:
                    os.remove(os.path.join(folder, entry))
                except OSError:
                    pass


def _on_engine(opt, items: list[dict], label, out_dir: str, started: list, stats: dict) -> Iterator[tuple]:
    """(task, reply) of each of `items` run on a fresh engine, kept in `started` while it runs so
    that a failure can stop it; the workers used and their peak memory go into `stats`."""
    started.append(seed_engine(opt, len(items), os.path.join(out_dir, "logs")))
    stats["workers"] = len(started[0].slots)
    for task, reply in run_tasks(started[0], items, label):
        stats["peak_memory_mb"] = max(stats.get("peak_memory_mb", 0), reply["peak_memory_mb"])
        yield task, reply
    started.pop().close()


def generate_rooms(opt: EngineOptions, count: int, out_dir: str, seed: int, *, progress=None, resume: bool = False,
                   stats: dict | None = None, **make_room_kwargs) -> list[str]:
    """addon.rooms.generate_rooms with its rooms made on the engine's workers (write_room each);
    `stats` gets the workers' count and peak memory (MB)."""
    from ..addon import rooms
    from ..addon.rooms.files import room_base

    out_dir = os.path.abspath(out_dir)
    stats = {} if stats is None else stats
    sent: list[int] = []
    started: list = []

    def run_seeds(seeds: list[int]) -> Iterator[int]:
        tasks = [{"kind": "room", "seed": s, "out_dir": out_dir, "kwargs": make_room_kwargs} for s in seeds]
        sent.extend(seeds)
        for task, _reply in _on_engine(opt, tasks, lambda t: f"room {t['seed']}", out_dir, started, stats):
            yield task["seed"]

    try:
        return rooms.generate_rooms(count, out_dir, seed, evaluate_factory=FACTORY, progress=progress,
                                    resume=resume, run_seeds=run_seeds, **make_room_kwargs)
    except BaseException:
        for engine in started:
            engine.close(stop=True)  # the workers stopped first, then their rooms' temporary files removed
        _remove_temporaries([room_base(out_dir, s) + ext for s in sent for ext in (".ply", ".labels.npy", ".json")])
        raise


def generate_dataset(opt: EngineOptions, out_dir: str, *, classes="all", count: int = 100, seed: int = 0,
                     mode: str = "mixed", n_points: int = 4096, sensor: str = "kinect", shard_size: int = 256,
                     overwrite: bool = False, progress=None, variation: float = 0.0, realism=(),
                     coords: str = "template", stats: dict | None = None) -> dict:
    """operators.jobs.generate_training_data with its shards made on the engine's workers (Ray
    actors; the same checks first, the shards written so far deleted on failure or interrupt)
    -> the manifest; `stats` as for generate_rooms."""
    from ..addon import datagen
    from ..addon.registry import load_registry

    reg = load_registry()
    selected, out_dir = datagen.check_dataset_request(out_dir, classes, count, seed, mode, n_points, opt.workers,
                                                      shard_size, sensor, overwrite, reg, variation=variation,
                                                      realism=tuple(realism), coords=coords)
    datagen.remove_dataset(out_dir)
    stats = {} if stats is None else stats
    started: list = []

    def run_shards(tasks: list[tuple]) -> Iterator[tuple[int, int]]:
        items = [{"kind": "shard", "args": t} for t in tasks]
        for _task, reply in _on_engine(opt, items, lambda t: f"shard {t['args'][0]}", out_dir, started, stats):
            yield reply["result"]

    try:
        return datagen.generate_dataset(selected, count, out_dir, seed=seed, mode=mode, n_points=n_points,
                                        workers=opt.workers, shard_size=shard_size, evaluate_factory=FACTORY,
                                        sensor=sensor, progress=progress, registry=reg, variation=variation,
                                        realism=tuple(realism), coords=coords, run_shards=run_shards)
    except BaseException:
        for engine in started:
            engine.close(stop=True)  # the workers stopped before their shards are deleted
        datagen.remove_dataset(out_dir, strict=False)  # no half data set left behind
        raise
