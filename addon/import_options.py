"""Import options of a scan, bpy-free: the up axis the user names (the rotation that stands the
scan upright in Blender) and a voxel decimation for big clouds (one point kept per voxel, with
its own colour, intensity and normal, so nothing is averaged into colours the scan never had)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from .errors import ScanToCADError
from .io_scan import ScanData

#: "auto": the file's own up axis where its format has one (E57), else the reconstruction's guess.
UP_AXES = ("auto", "+z", "-z", "+y", "-y", "+x", "-x")
MAX_VOXELS_PER_AXIS = 2 ** 21  # three 21-bit cell indices pack into one int64 key


def check_up_axis(up_axis: str) -> str:
    if up_axis not in UP_AXES:
        raise ScanToCADError(f"Unknown up axis '{up_axis}'; choose one of {', '.join(UP_AXES)}.")
    return up_axis


def up_to_z(up_axis: str) -> np.ndarray:
    """(3, 3) float64 proper rotation taking `up_axis` to +z (the identity for auto and +z)."""
    if check_up_axis(up_axis) in ("auto", "+z"):
        return np.eye(3)
    sign = 1.0 if up_axis[0] == "+" else -1.0
    axis = "xyz".index(up_axis[1])
    if axis == 2:  # -z: half a turn about x
        return np.diag([1.0, -1.0, -1.0])
    up = np.zeros(3)
    up[axis] = sign
    z = np.array([0.0, 0.0, 1.0])
    k = np.cross(up, z)  # a quarter turn about up x z takes up to z
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + K + K @ K  # Rodrigues with sin = 1, cos = 0


def voxel_indices(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(M,) int64 sorted indices of the first point (in file order) of every occupied voxel
    of `voxel_size` metres. points: (N, 3) float64."""
    if not (isinstance(voxel_size, (int, float)) and math.isfinite(voxel_size) and voxel_size > 0):
        raise ScanToCADError(f"The decimation voxel size must be a positive distance in metres, got {voxel_size!r}.")
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    lo = points.min(axis=0)
    cells = np.floor((points - lo) / voxel_size).astype(np.int64)
    span = cells.max(axis=0) + 1
    if (span > MAX_VOXELS_PER_AXIS).any():
        raise ScanToCADError(f"A decimation voxel of {voxel_size} m is too small for a scan "
                             f"{float((points.max(axis=0) - lo).max()):.1f} m across; choose a larger one.")
    key = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
    _, first = np.unique(key, return_index=True)
    return np.sort(first)


def decimate(scan: ScanData, voxel_size: float) -> ScanData:
    """The scan with one point per voxel of `voxel_size` m (0: the scan unchanged)."""
    if voxel_size == 0:
        return scan
    keep = voxel_indices(scan.points, voxel_size)
    if len(keep) == scan.n_points:
        return scan
    pick = {f: getattr(scan, f)[keep] for f in ("points", "colors", "intensity", "normals")
            if getattr(scan, f) is not None}
    return dataclasses.replace(scan, **pick)
