"""What every stage shares: the progress / cancel / timing helper, the open3d point
cloud wrapper and the grouping of labelled points."""
from __future__ import annotations

import time

import numpy as np
import open3d as o3d

from ..errors import Cancel, Cancelled, Progress  # noqa: F401 (Cancel, Progress: re-exported)


class _Stages:
    """Progress, cancel and per-stage timing in one place."""

    def __init__(self, progress: Progress | None, cancel: Cancel | None):
        self.progress, self.cancel_cb = progress, cancel
        self.timings: dict[str, float] = {}
        self._t0 = self._t = time.perf_counter()

    def check(self) -> None:
        if self.cancel_cb is not None and self.cancel_cb():
            raise Cancelled()

    def report(self, fraction: float, text: str) -> None:
        self.check()
        if self.progress is not None:
            self.progress(min(max(fraction, 0.0), 1.0), text)

    def done(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self._t
        self._t = now

    def total(self) -> None:
        self.timings["total"] = time.perf_counter() - self._t0



def _pcd(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def _group_indices(labels: np.ndarray) -> dict[int, np.ndarray]:
    """{label: indices} for labels >= 0, vectorised grouping."""
    order = np.argsort(labels, kind="stable")
    sl = labels[order]
    start = np.searchsorted(sl, 0)
    order, sl = order[start:], sl[start:]
    if len(sl) == 0:
        return {}
    cuts = np.nonzero(np.diff(sl))[0] + 1
    return {int(sl[g[0]]): g_idx for g, g_idx in
            zip(np.split(np.arange(len(sl)), cuts), np.split(order, cuts))}
