"""Colour ramps for point-to-mesh deviations (no bpy).

The ramp is a jet-like blue -> cyan -> green -> yellow -> red scale:
0 (point on the fitted surface) is blue, ``vmax`` and beyond is red.
"""
from __future__ import annotations

import numpy as np

from .errors import ScanToCADError

# (position in [0, 1], linear RGB) stops of the ramp.
_STOPS = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
_COLOURS = np.array([
    [0.0, 0.0, 1.0],   # blue: on the surface
    [0.0, 1.0, 1.0],   # cyan
    [0.0, 1.0, 0.0],   # green
    [1.0, 1.0, 0.0],   # yellow
    [1.0, 0.0, 0.0],   # red: at or beyond vmax
])

# Colour for points that belong to no fitted object (NaN deviation).
NO_DEVIATION_COLOUR = (0.5, 0.5, 0.5)


def deviation_colors(d: np.ndarray, vmax: float) -> np.ndarray:
    """Map unsigned deviations to colours.

    d: (N,) distances in metres (NaN = no fitted object -> grey).
    vmax: distance (m) shown as pure red; the range of the ramp is [0, vmax].
    Returns (N, 3) float32 RGB in [0, 1].
    """
    if not np.isfinite(vmax) or vmax <= 0:
        raise ScanToCADError(f"The colour-map range must be a positive distance, got {vmax!r}")
    d = np.asarray(d, dtype=np.float64).reshape(-1)
    t = np.clip(d / vmax, 0.0, 1.0)
    out = np.empty((d.shape[0], 3), dtype=np.float32)
    for c in range(3):
        out[:, c] = np.interp(t, _STOPS, _COLOURS[:, c])
    out[~np.isfinite(d)] = NO_DEVIATION_COLOUR
    return out
