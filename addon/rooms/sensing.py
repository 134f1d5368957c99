"""Sensing: the room's parts as one mesh, sensor poses that see the instances
(visibility by ray casting), room-scale outliers and the points' colours."""
from __future__ import annotations

import numpy as np

from .. import scanner
from ..errors import ScanToCADError
from .common import _CANDIDATES, _VIS_SAMPLES, pose_matrix
from .layout import _Layout


def _combine(parts: list[dict]):
    Vs, Fs, part_of_face, off = [], [], [], 0
    for k, p in enumerate(parts):
        Vs.append(p["V"])
        Fs.append(p["F"] + off)
        part_of_face.append(np.full(len(p["F"]), k, dtype=np.int32))
        off += len(p["V"])
    return np.concatenate(Vs), np.concatenate(Fs), np.concatenate(part_of_face)


def _visibility(scene, eye: np.ndarray, samples: np.ndarray, owner: np.ndarray, face_label: np.ndarray,
                pose: np.ndarray, sensor: scanner.Sensor) -> np.ndarray:
    """Per sample point (n,3): seen from `pose` (in the field of view, in range, not occluded)."""
    import open3d as o3d
    d = samples - eye
    dist = np.linalg.norm(d, axis=1)
    d /= dist[:, None]
    rays = np.concatenate([np.broadcast_to(eye, d.shape), d], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)
    t = hit["t_hit"].numpy()
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    ok = np.isfinite(t) & (np.abs(t - dist) < 0.03)
    ok &= face_label[np.where(prim < len(face_label), prim, 0)] == owner
    ok &= (dist >= sensor.min_range) & (dist <= sensor.max_range)
    cam = (samples - eye) @ pose[:3, :3]
    if sensor.kind == "pinhole":
        z = cam[:, 2]
        f = sensor.focal
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam[:, 0] / z * f + 0.5 * sensor.width
            v = cam[:, 1] / z * f + 0.5 * sensor.height
        ok &= (z > 0.1) & (u >= 0) & (u < sensor.width) & (v >= 0) & (v < sensor.height)
    else:
        el = np.degrees(np.arctan2(-cam[:, 1], np.hypot(cam[:, 0], cam[:, 2])))
        ok &= (el >= sensor.el_min_deg) & (el <= sensor.el_max_deg)
    return ok


def _choose_poses(L: _Layout, rng, placed: list[dict], V, F, face_label, n_sensors: int,
                  sensor: scanner.Sensor, n_max: int | None = None) -> np.ndarray:
    """Sensor poses inside the room that see as much of the instances as they can.

    n_sensors poses, then (up to n_max) more while some instance is still unseen
    (less than 10% of its visibility samples seen), as an operator scans until done."""
    n_max = n_sensors if n_max is None else max(n_max, n_sensors)
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    samples, owner = [], []
    for i, p in enumerate(placed):
        Vw = p["V"] @ pose_matrix(p["position"], p["yaw"])[:3, :3].T + p["position"]
        samples.append(scanner.sample_surface(Vw, p["F"], _VIS_SAMPLES, rng))
        owner.append(np.full(_VIS_SAMPLES, i))
    samples = np.concatenate(samples)
    owner = np.concatenate(owner)
    centers = np.array([s.mean(axis=0) for s in np.split(samples, len(placed))])
    coverage = np.zeros(len(samples), dtype=bool)
    poses = []
    for k in range(n_max):
        if k >= n_sensors and all(coverage[owner == i].mean() >= 0.1 for i in range(len(placed))):
            break
        best, best_score = None, -1.0
        seen_frac = np.array([coverage[owner == i].mean() for i in range(len(placed))])
        weight = np.where(seen_frac < 0.3, 3.0, 1.0)
        for _c in range(_CANDIDATES):
            for _t in range(50):
                xy = rng.uniform([-L.W / 2 + 0.35, -L.D / 2 + 0.35], [L.W / 2 - 0.35, L.D / 2 - 0.35])
                if sensor.kind == "pinhole" and rng.random() < 0.7:
                    # a depth camera mostly stands back near a wall to take in the room
                    # (half the time in a corner, which takes in the most)
                    band = rng.uniform(0.35, 1.2, 2)
                    sx, sy = rng.choice([-1.0, 1.0], 2)
                    corner = rng.random() < 0.5
                    if corner or rng.random() < 0.5:
                        xy[0] = sx * (L.W / 2 - band[0])
                    if corner or xy[0] != sx * (L.W / 2 - band[0]):
                        xy[1] = sy * (L.D / 2 - band[1])
                if L.point_clear(xy, 0.35):
                    break
            else:
                continue
            z = rng.uniform(0.8, 2.0) if sensor.kind == "pinhole" else rng.uniform(0.9, 1.8)
            eye = np.array([xy[0], xy[1], z])
            if sensor.kind == "pinhole":
                wsel = weight / weight.sum()
                focus = centers[int(rng.choice(len(placed), p=wsel))] if rng.random() < 0.5 else \
                    (centers * wsel[:, None]).sum(axis=0)
                target = np.array([focus[0], focus[1], 0.0]) + np.array([*rng.normal(0, 0.3, 2), rng.uniform(0.2, 0.6)])
                if np.linalg.norm(target[:2] - eye[:2]) < 0.8:
                    continue
            else:
                target = np.array([0.0, 0.0, z]) if np.linalg.norm(xy) > 0.3 else np.array([1.0, 0.0, z])
            pose = scanner.look_at(eye, target)
            vis = _visibility(scene, eye, samples, owner, face_label, pose, sensor)
            frac = np.array([vis[owner == i].mean() for i in range(len(placed))])
            new = np.array([(vis & ~coverage)[owner == i].mean() for i in range(len(placed))])
            # seeing every instance at all counts most, then what is new, then what is seen
            gain = 0.5 * (frac >= 0.1) + new + 0.25 * frac
            score = float((weight * gain).sum())
            if score > best_score:
                best, best_score, best_vis = pose, score, vis
        if best is None:
            raise ScanToCADError("No free place for a sensor in the room")
        poses.append(best)
        coverage |= best_vis
    return np.stack(poses)


def _add_outliers(pts, prim, sidx, poses, fraction: float, rng):
    """Room-scale outliers (scanner.scan_mesh's own scatter the whole bounding box, which
    for a room is its whole volume): half flying pixels on the rays between the sensor and
    the surface (mostly close to the surface, as at depth edges), half points scattered a
    few centimetres off the surfaces. Each stays with its sensor's points (sensor order)."""
    n_out = int(round(fraction * len(pts)))
    if n_out == 0 or len(pts) == 0:
        return pts, prim, sidx
    pick = np.sort(rng.integers(0, len(pts), n_out))
    eye = poses[sidx[pick], :3, 3]
    n_fly = n_out // 2
    frac = 1.0 - rng.beta(1.0, 4.0, n_fly) * 0.7  # 0.3..1 of the range, most near 1
    fly = eye[:n_fly] + (pts[pick[:n_fly]] - eye[:n_fly]) * frac[:, None]
    near = pts[pick[n_fly:]] + rng.normal(0.0, 0.04, (n_out - n_fly, 3))
    out = np.concatenate([fly, near])
    # insert them after their own sensor's points so the cloud stays in sensor order
    order = np.argsort(np.concatenate([sidx, sidx[pick]]), kind="stable")
    pts = np.concatenate([pts, out])[order]
    prim = np.concatenate([prim, np.full(n_out, -1, dtype=prim.dtype)])[order]
    sidx = np.concatenate([sidx, sidx[pick]])[order]
    return pts, prim, sidx


def _shade(points, prim, sensor_index, poses, V, F, part_of_face, parts, rng):
    """Per-point colours: the part's material (a second one below a split height for
    furniture legs and the robot's base; a floor texture), Lambert-like shading towards
    the sensor, and noise. Outliers get a washed-out grey (mixed pixels)."""
    n = len(points)
    hit = np.flatnonzero(prim >= 0)
    ph = prim[hit]
    # per-face quantities (few faces), gathered per point
    fa, fb, fc = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    fn = np.cross(fb - fa, fc - fa)
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    mats = np.array([p["material"] for p in parts], np.float32)
    mats2 = np.array([p.get("material2", p["material"]) for p in parts], np.float32)
    split = np.array([p.get("split_z", -1.0) for p in parts], np.float32)
    part = part_of_face[ph]
    P = points[hit].astype(np.float32)
    base = mats[part]
    low = np.flatnonzero(P[:, 2] < split[part])
    base[low] = mats2[part[low]]
    fl_part = [k for k, p in enumerate(parts) if p["kind"] == "floor"]
    if fl_part:
        fp = parts[fl_part[0]]
        fl = np.flatnonzero(part == fl_part[0])
        xy = P[fl, :2]
        if fp["texture"] == "tiles":
            s = np.float32(fp["tile"])
            fr = np.abs((xy / s + 0.5) % 1.0 - 0.5) * s  # distance to the nearest grout line
            tile_id = np.floor(xy / s)
            m = 1.0 + 0.04 * np.sin(tile_id[:, 0] * 12.9898 + tile_id[:, 1] * 78.233)
            m[(fr < 0.004).any(axis=1)] *= 0.6
        else:  # concrete: low-frequency mottling
            m = 1.0 + 0.05 * np.sin(xy[:, 0] * 3.1 + 1.3) * np.sin(xy[:, 1] * 2.7 + 0.4) \
                + 0.03 * np.sin(xy[:, 0] * 11.0 + xy[:, 1] * 7.0)
        base[fl] *= m[:, None].astype(np.float32)
    ray = P - poses[sensor_index[hit], :3, 3].astype(np.float32)
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    cosang = np.abs(np.einsum("ij,ij->i", fn[ph].astype(np.float32), ray))
    shade = (0.5 + 0.5 * cosang) * (1.0 + 0.03 * rng.standard_normal(len(ph), dtype=np.float32))
    rgb = np.empty((n, 3), np.float32)
    rgb[hit] = base * shade[:, None]
    miss = np.flatnonzero(prim < 0)
    rgb[miss] = rng.uniform(0.3, 0.75, (len(miss), 1)).astype(np.float32)
    rgb += rng.standard_normal((n, 3), dtype=np.float32) * np.float32(4.0 / 255.0)
    return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
