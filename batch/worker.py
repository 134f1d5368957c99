"""The batch worker: loads Blender, the core and the models once, then turns one scan after
another into its files (operators.files_job.reconstruct_to_files) and its index row. The local
engine runs it in a worker process (serve), the Ray engine as an actor (engines.RayWorker)."""
from __future__ import annotations

import os
import resource
import signal
import sys
import time

# One thread per declared CPU in each worker: N workers on N cores, no oversubscription.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


def thread_env(cpus: int) -> dict[str, str]:
    return {v: str(max(1, int(cpus))) for v in THREAD_VARIABLES}


def limit_threads(cpus: int) -> None:
    """The thread pools of the libraries already loaded (open3d's, the BLAS and OpenMP ones
    threadpoolctl sees) to `cpus` threads; thread_env covers those loaded later."""
    n = max(1, int(cpus))
    import open3d

    open3d.utility.set_max_threads(n)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: only speed depends on it
        return
    threadpool_limits(limits=n)


def one_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type where it is not the user-facing error)."""
    from ..addon.errors import ScanToCADError

    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return text if isinstance(exc, ScanToCADError) else f"{type(exc).__name__}: {text}".rstrip(": ")


class Worker:
    """config: settings (NAME=VALUE overrides, already checked by the parent), unit, glb, render,
    render_size, model_files, out_dir."""

    def __init__(self, config: dict):
        t0, c0 = time.perf_counter(), time.process_time()
        from ..addon.reconstruct.settings import ReconstructSettings, override_settings
        from ..addon.reconstruct import pipeline  # noqa: F401 - open3d, scipy and the pipeline, loaded once here
        from ..operators import files_job, jobs  # imports bpy

        self.files_job = files_job
        self.config = dict(config)
        self.settings = override_settings(ReconstructSettings(), config["settings"])
        self.settings.validate()
        if config.get("render"):
            files_job.check_render_size(config["render_size"])  # a bad size stops the batch (exit 2)
        self.models = jobs.find_models(self.settings.model, config.get("model_files"), threads=config.get("cpus", 1))
        limit_threads(config.get("cpus", 1))
        self.startup_s = time.perf_counter() - t0
        self.startup_cpu_s = time.process_time() - c0
        self.served = 0

    def run(self, task: dict) -> dict:
        """task: name, path -> the row's results: status, message, objects, classes, unidentified,
        seconds, outputs (relative to out_dir), warnings, worker (pid)."""
        from . import index

        c, name = self.config, task["name"]
        print(f"[worker {os.getpid()}] start {name}: {task['path']}", flush=True)
        paths = index.output_paths(c["out_dir"], name, c)
        files = self.files_job.ReconstructFiles(blend=paths["blend"], glb=paths.get("glb"), report=paths["report"],
                                                render=paths.get("preview"), render_size=tuple(c["render_size"]))
        row = {"status": "failed", "message": "", "objects": 0, "classes": {}, "unidentified": 0,
               "seconds": {}, "outputs": {}, "warnings": [], "worker": os.getpid()}
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            res = self.files_job.reconstruct_to_files(task["path"], files, self.settings, models=self.models,
                                                      unit=c["unit"])
        except MemoryError:
            row["message"] = "Not enough memory for this scan."
        except Exception as exc:  # noqa: BLE001 - any failure (ScanToCADError above all) is this scan's row
            row["message"] = one_line(exc)
        else:
            r = res.job.result
            row.update(status="done", objects=len(r.objects), unidentified=len(r.unidentified),
                       warnings=list(res.warnings))
            for fo in r.objects:
                row["classes"][fo.class_name] = row["classes"].get(fo.class_name, 0) + 1
            written = {os.path.abspath(p) for p in res.written}
            row["outputs"] = {k: os.path.relpath(p, c["out_dir"]) for k, p in paths.items() if p in written}
            row["seconds"] = {"import": res.timings.get("import", 0.0), "reconstruct": r.timings.get("total", 0.0),
                              "write": res.timings.get("write", 0.0), "render": res.timings.get("render", 0.0)}
        row["seconds"]["total"] = time.perf_counter() - t0
        row["seconds"]["cpu"] = time.process_time() - c0  # all the worker's threads: > total where they overlap
        row["peak_memory_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)  # the worker's so far
        row["seconds"] = {k: round(v, 3) for k, v in row["seconds"].items()}
        self.served += 1
        print(f"[worker {os.getpid()}] {row['status']} {name} in {row['seconds']['total']:.1f} s"
              f"{': ' + row['message'] if row['message'] else ''}", flush=True)
        return row


def _own_session() -> None:
    """A session of its own: where Linux shares the CPU between sessions (autogroup, on here and on
    many desktops), the workers of one batch would share one session's share, so a second worker
    gained nothing while other sessions ran (docs/batch.md). The parent still stops it (SIGTERM)."""
    try:
        os.setsid()
    except (OSError, AttributeError):  # already a session leader, or not on a POSIX system
        pass


def _quiet_signals() -> None:
    """Ctrl-C reaches the whole process group: the parent alone decides, so a worker ignores
    SIGINT; SIGTERM (the parent stopping it) removes its temporary files and exits."""
    from ..addon import interrupts

    interrupts.install()
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def serve(conn, config: dict, log_path: str, make=None, what: str = "A batch worker") -> None:
    """A local worker process: messages to the parent ("ready", pid, startup s), ("row", row),
    ("fatal", message); tasks from it until None or the pipe closes. `make(config)` builds the
    worker (default Worker: scans; batch.shards passes its SeedWorker), `what` names it in errors."""
    _own_session()
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)  # Blender's messages and a crash's trace go to the worker's log
    os.dup2(fd, 2)
    os.close(fd)
    os.environ.update(thread_env(config.get("cpus", 1)))
    _quiet_signals()
    try:
        worker = (make or Worker)(config)
    except Exception as exc:  # noqa: BLE001 - a worker that cannot start stops the run with its reason
        conn.send(("fatal", f"{what} could not start: {one_line(exc)}"))
        return
    _quiet_signals()  # Blender may have replaced the handlers
    conn.send(("ready", os.getpid(), worker.startup_s, getattr(worker, "startup_cpu_s", None)))
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            _exit_now()
        conn.send(("row", worker.run(task)))
        sys.stdout.flush()


def _exit_now() -> None:
    """The end of a worker told to stop, whose outputs are all committed: Blender's session
    folder removed and the process ended without Blender's and Python's teardown (freeing
    what the system frees anyway: 0.2 s instead of about 1.8 s on a loaded 2-core machine,
    time the batch waits for)."""
    import shutil

    bpy = sys.modules.get("bpy")
    session = bpy.app.tempdir if bpy is not None else ""
    if os.path.basename(os.path.normpath(session or "/")).startswith("blender_"):  # this process's own
        shutil.rmtree(session, ignore_errors=True)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)