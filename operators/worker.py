"""A long job in a worker thread while Blender stays responsive: the thread runs the
bpy-free core; every template evaluation it needs is queued and answered on the main
thread (bpy is main-thread only) by `pump()`, which the modal operator's timer calls.
Reconstruct Scene (ReconstructWorker) and Generate Training Data
(datagen_ops.GenerationRunner) share it."""
from __future__ import annotations

import queue
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from ..addon.errors import Cancelled, ScanToCADError

if TYPE_CHECKING:
    from .jobs import ReconstructJob


class MainThreadEvaluate:
    """evaluate() for a worker thread: each call is queued and answered by `pump()`
    on the main thread (templates are evaluated with bpy, which is main-thread only)."""

    def __init__(self, cancelled: threading.Event):
        self.requests: queue.Queue = queue.Queue()
        self.cancelled = cancelled
        self.served = 0  # evaluations answered

    def __call__(self, class_name, params):
        box: dict = {}
        done = threading.Event()
        self.requests.put((class_name, np.array(params, dtype=np.float64), box, done))
        while not done.wait(0.05):
            if self.cancelled.is_set():
                raise Cancelled()
        if "error" in box:
            raise box["error"]
        return box["value"]

    def pump(self, evaluator, budget_s: float = 0.03, limit: int | None = None, stop=None) -> int:
        """Answer queued requests with `evaluator` for up to budget_s seconds (main thread),
        at most `limit` of them, returning early once `stop()` is true (the worker ended);
        returns how many."""
        t_end = time.perf_counter() + budget_s
        n = 0
        while limit is None or n < limit:
            left = t_end - time.perf_counter()
            if left <= 0 or (stop is not None and stop()):
                return n
            try:
                class_name, params, box, done = self.requests.get(timeout=min(left, 0.01))
            except queue.Empty:
                continue
            try:
                box["value"] = evaluator(class_name, params)
            except BaseException as exc:  # handed to the worker, which raises it
                box["error"] = exc
            done.set()
            n += 1
            self.served += 1
        return n


class Worker:
    """`run()` in a background thread, its evaluations through a MainThreadEvaluate
    (`self.evaluate`), its progress in `fraction`/`text`; `error` holds what it raised
    (Cancelled included) once `done`."""

    name = "scan_to_cad worker"

    def __init__(self):
        self.cancelled = threading.Event()
        self.evaluate = MainThreadEvaluate(self.cancelled)
        self.fraction, self.text = 0.0, "Starting"
        self.error: BaseException | None = None
        self.thread: threading.Thread | None = None
        self.started = self.ended = None

    def run(self) -> None:
        """The job, in the thread: evaluate with self.evaluate, report to self._progress,
        stop when self.cancelled is set."""
        raise NotImplementedError

    def _progress(self, fraction: float, text: str) -> None:
        self.fraction, self.text = float(fraction), text

    def _run(self) -> None:
        try:
            self.run()
        except BaseException as exc:  # a bug too: reported by the caller rather than lost in the thread
            self.error = exc
        finally:
            self.ended = time.perf_counter()

    def start(self):
        self.started = time.perf_counter()
        self.thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self.thread.start()
        return self

    def cancel(self) -> None:
        self.cancelled.set()

    @property
    def done(self) -> bool:
        return self.thread is not None and not self.thread.is_alive()

    def pump(self, evaluator, budget_s: float = 0.03, limit: int | None = None) -> int:
        """Answer the thread's evaluations on the main thread (MainThreadEvaluate.pump)."""
        return self.evaluate.pump(evaluator, budget_s, limit, stop=lambda: self.done)

    @property
    def seconds(self) -> float:
        if self.started is None:
            return 0.0
        return (self.ended or time.perf_counter()) - self.started


class ReconstructWorker(Worker):
    """jobs.compute_reconstruction in a thread; the caller pumps evaluations on the main
    thread and reads progress. Used by the modal operator (and its test)."""

    name = "scan_to_cad reconstruct"

    def __init__(self, job: ReconstructJob):
        super().__init__()
        self.job = job

    def run(self) -> None:
        from .jobs import compute_reconstruction

        compute_reconstruction(self.job, self.evaluate, self._progress, self.cancelled.is_set)

    def wait(self, evaluator, timeout: float | None = None) -> None:
        """Pump until the worker ends (for scripts and tests without an event loop)."""
        t_end = None if timeout is None else time.perf_counter() + timeout
        while not self.done:
            self.pump(evaluator, 0.05)
            if t_end is not None and time.perf_counter() > t_end:
                raise ScanToCADError("The reconstruction did not finish in time.")
        self.thread.join()
