"""Virtual sensors: surface sampling, ray-cast depth scans, hidden point removal.

Pure numpy + open3d; never imports bpy. Meshes come in as (V (n,3), F (m,3)).

Sensor poses are 4x4 camera-to-world matrices in the OpenCV convention: the
columns of the rotation are the camera's x (right), y (down) and z (forward,
the viewing direction) axes in world coordinates; the last column is the
sensor's position.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import numpy as np

from .errors import ScanToCADError

# Kinect-v1-like axial noise sigma(z) = a + c z^2 through 1.5 mm at 1 m and 10 mm at 3 m.
_KINECT_C = (0.010 - 0.0015) / (3.0 ** 2 - 1.0 ** 2)
_KINECT_A = 0.0015 - _KINECT_C


@dataclass(frozen=True)
class Sensor:
    """A virtual depth sensor.

    kind "pinhole": width x height pixels over hfov_deg (square pixels), noise
    along the depth axis. kind "spherical": an angular grid (terrestrial laser
    scanner) of step res_deg over elevations [el_min_deg, el_max_deg], all
    azimuths, noise along the range. sigma(d) = noise_a + noise_b d + noise_c d^2 metres.
    Grazing hits (incidence angle between grazing_deg and 90) are dropped with a
    probability rising linearly from 0 to 1 at grazing_max_deg.
    """
    name: str
    kind: str
    width: int = 640
    height: int = 480
    hfov_deg: float = 57.0
    res_deg: float = 0.1
    el_min_deg: float = -55.0
    el_max_deg: float = 90.0
    min_range: float = 0.4
    max_range: float = 7.0
    noise_a: float = 0.0
    noise_b: float = 0.0
    noise_c: float = 0.0
    grazing_deg: float = 70.0
    grazing_max_deg: float = 88.0
    outlier_fraction: float = 0.02

    def sigma(self, d) -> np.ndarray:
        """Noise standard deviation (m) at depth/range d (m)."""
        d = np.asarray(d, dtype=np.float64)
        return self.noise_a + self.noise_b * d + self.noise_c * d * d

    @property
    def focal(self) -> float:
        return 0.5 * self.width / np.tan(np.radians(0.5 * self.hfov_deg))


SENSORS: dict[str, Sensor] = {
    "kinect": Sensor("kinect", "pinhole", width=640, height=480, hfov_deg=57.0,
                     min_range=0.4, max_range=7.0, noise_a=_KINECT_A, noise_c=_KINECT_C,
                     grazing_deg=70.0, grazing_max_deg=88.0, outlier_fraction=0.02),
    "laser": Sensor("laser", "spherical", res_deg=0.1, el_min_deg=-55.0, el_max_deg=90.0,
                    min_range=0.3, max_range=80.0, noise_a=0.0025, noise_b=0.0001,
                    grazing_deg=78.0, grazing_max_deg=89.5, outlier_fraction=0.01),
}


def get_sensor(sensor: str | Sensor) -> Sensor:
    if isinstance(sensor, Sensor):
        return sensor
    try:
        return SENSORS[sensor]
    except KeyError:
        raise ScanToCADError(f"Unknown sensor '{sensor}'; choose one of {', '.join(SENSORS)}") from None


def _check_mesh(V, F) -> tuple[np.ndarray, np.ndarray]:
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise ScanToCADError(f"Expected a triangle mesh (V (n,3), F (m,3)); got V {V.shape}, F {F.shape}")
    if F.min() < 0 or F.max() >= len(V):
        raise ScanToCADError("Mesh face indices point outside the vertex array")
    return V, F.astype(np.int64)


def sample_surface(V, F, n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform area-weighted sampling of the mesh surface -> (n, 3) float64."""
    V, F = _check_mesh(V, F)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = area.sum()
    if not np.isfinite(total) or total <= 0:
        raise ScanToCADError("The mesh has no surface area to sample")
    tri = rng.choice(len(F), size=n, p=area / total)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    w0, w1, w2 = 1.0 - r1, r1 * (1.0 - r2), r1 * r2
    return w0[:, None] * a[tri] + w1[:, None] * b[tri] + w2[:, None] * c[tri]


def look_at(eye, target) -> np.ndarray:
    """Camera-to-world (4, 4) for a sensor at eye looking at target (OpenCV axes, world Z up)."""
    eye = np.asarray(eye, dtype=np.float64)
    fwd = np.asarray(target, dtype=np.float64) - eye
    norm = np.linalg.norm(fwd)
    if norm < 1e-9:
        raise ScanToCADError("Sensor position and look-at point coincide")
    fwd /= norm
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:  # looking straight up/down
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, fwd, eye
    return pose


def random_sensor_poses(rng: np.random.Generator, target_center, n: int | None = None,
                        distance=(1.2, 4.0), height=(0.5, 2.0), look_offset: float = 0.1) -> np.ndarray:
    """1-3 (or n) sensors around and above the target -> (n, 4, 4) camera-to-world.

    Horizontal distance uniform in `distance` (m), absolute height in `height` (m),
    azimuth uniform; each looks at target_center + a Gaussian offset (sigma look_offset m)."""
    target_center = np.asarray(target_center, dtype=np.float64)
    if n is None:
        n = int(rng.integers(1, 4))
    poses = np.empty((n, 4, 4))
    for i in range(n):
        az = rng.uniform(0.0, 2.0 * np.pi)
        dist = rng.uniform(*distance)
        eye = np.array([target_center[0] + dist * np.cos(az), target_center[1] + dist * np.sin(az),
                        rng.uniform(*height)])
        target = target_center + rng.normal(0.0, look_offset, 3)
        poses[i] = look_at(eye, target)
    return poses


def _pinhole_window(sensor: Sensor, cam_pts: np.ndarray):
    """Pixel window [u0,u1) x [v0,v1) covering the projection of cam_pts (k,3), or None."""
    z = cam_pts[:, 2]
    if np.all(z <= 1e-3):
        return None
    if np.any(z <= 1e-3):  # the object straddles the image plane: cast the whole frame
        return 0, sensor.width, 0, sensor.height
    f = sensor.focal
    u = cam_pts[:, 0] / z * f + 0.5 * sensor.width
    v = cam_pts[:, 1] / z * f + 0.5 * sensor.height
    u0, u1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 1, sensor.width)
    v0, v1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 1, sensor.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, u1, v0, v1


@lru_cache(maxsize=8)
def _pinhole_grid(sensor: Sensor) -> np.ndarray:
    """Unit ray directions of every pixel in camera axes, (height, width, 3) float32 (cached)."""
    f = sensor.focal
    uu, vv = np.meshgrid(np.arange(sensor.width), np.arange(sensor.height))
    d = np.stack([(uu + 0.5 - 0.5 * sensor.width) / f, (vv + 0.5 - 0.5 * sensor.height) / f,
                  np.ones(uu.shape)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    d = d.astype(np.float32)
    d.setflags(write=False)
    return d


def _pinhole_rays(sensor: Sensor, window) -> np.ndarray:
    u0, u1, v0, v1 = window
    return _pinhole_grid(sensor)[v0:v1, u0:u1].reshape(-1, 3)


def _spherical_angles(cam_pts: np.ndarray):
    az = np.degrees(np.arctan2(cam_pts[:, 0], cam_pts[:, 2]))
    el = np.degrees(np.arctan2(-cam_pts[:, 1], np.hypot(cam_pts[:, 0], cam_pts[:, 2])))
    return az, el


def _spherical_window(sensor: Sensor, cam_pts: np.ndarray | None):
    """Grid index window over (azimuth, elevation) covering cam_pts (k,3); None = full sphere."""
    n_az = int(round(360.0 / sensor.res_deg))
    n_el = int(round((sensor.el_max_deg - sensor.el_min_deg) / sensor.res_deg))
    if cam_pts is None:
        return 0, n_az, 0, n_el
    az, el = _spherical_angles(cam_pts)
    margin = 1.0
    behind = cam_pts[:, 2] <= 0
    if np.any(behind) or az.max() - az.min() > 170:
        a0, a1 = 0, n_az
    else:
        a0 = max(int(np.floor((az.min() - margin + 180.0) / sensor.res_deg)), 0)
        a1 = min(int(np.ceil((az.max() + margin + 180.0) / sensor.res_deg)), n_az)
    e0 = max(int(np.floor((el.min() - margin - sensor.el_min_deg) / sensor.res_deg)), 0)
    e1 = min(int(np.ceil((el.max() + margin - sensor.el_min_deg) / sensor.res_deg)), n_el)
    if a0 >= a1 or e0 >= e1:
        return None
    return a0, a1, e0, e1


def _spherical_rays(sensor: Sensor, window, step: int = 1) -> np.ndarray:
    a0, a1, e0, e1 = window
    az = np.radians((np.arange(a0, a1, step) + 0.5) * sensor.res_deg - 180.0)
    el = np.radians((np.arange(e0, e1, step) + 0.5) * sensor.res_deg + sensor.el_min_deg)
    A, E = np.meshgrid(az, el)
    A, E = A.ravel(), E.ravel()
    return np.stack([np.cos(E) * np.sin(A), -np.sin(E), np.cos(E) * np.cos(A)], axis=1)


def _window_dirs(sensor: Sensor, win, flat: np.ndarray | None = None, step: int = 1) -> np.ndarray:
    """Unit camera-axis directions of the window's cells, (k,3) float32: all of them
    (every `step`-th row and column), or those at flat (row-major) indices `flat`."""
    a0, a1, e0, e1 = win
    if flat is None:
        if sensor.kind == "pinhole":
            return _pinhole_grid(sensor)[e0:e1:step, a0:a1:step].reshape(-1, 3)
        return _spherical_rays(sensor, (a0, a1, e0, e1), step).astype(np.float32)
    row, col = np.divmod(flat, a1 - a0)
    if sensor.kind == "pinhole":
        return _pinhole_grid(sensor)[e0 + row, a0 + col]
    A = np.radians((a0 + col + 0.5) * sensor.res_deg - 180.0)
    E = np.radians((e0 + row + 0.5) * sensor.res_deg + sensor.el_min_deg)
    return np.stack([np.cos(E) * np.sin(A), -np.sin(E), np.cos(E) * np.cos(A)], axis=1).astype(np.float32)


def _make_scene(V, F):
    import open3d as o3d  # heavy import kept local so `import scanner` is cheap
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(V, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(F, dtype=np.uint32)))
    return scene


def _with_outliers(pts, prim, t, d, r, box, fraction: float, rng: np.random.Generator):
    """One view's hits plus fraction x as many outliers: half flying pixels along the rays
    (short of their hit), half scattered in the mesh's box grown by 15 cm -> (points,
    primitive ids with -1 for the outliers, outlier mask)."""
    n_out = int(round(fraction * len(pts)))
    outl = np.zeros(len(pts), dtype=bool)
    if n_out:
        n_fly = n_out // 2
        pick = rng.integers(0, len(pts), n_fly)
        fly = t + d[pick] * (r[pick] * rng.uniform(0.3, 0.98, n_fly))[:, None]
        scattered = rng.uniform(box[0] - 0.15, box[1] + 0.15, (n_out - n_fly, 3))
        pts = np.concatenate([pts, fly, scattered])
        prim = np.concatenate([prim, np.full(n_out, -1, dtype=np.int64)])
        outl = np.concatenate([outl, np.ones(n_out, dtype=bool)])
    return pts, prim, outl


def scan_mesh(V, F, poses, sensor: str | Sensor, rng: np.random.Generator, *,
              window: bool = True, noise: bool = True, outliers: bool = True,
              grazing: bool = True, nthreads: int = 0,
              max_points: int | None = None) -> tuple[np.ndarray, dict]:
    """Ray-cast a mesh from each sensor pose, as a real depth sensor sees it.

    V (n,3), F (m,3): the scene mesh (world coordinates). poses (s,4,4): camera-to-world.
    Only the pixels whose rays can reach the mesh (projected vertex window) are
    cast when `window`; otherwise the full frame. Hidden parts are missing, density
    falls with range, grazing hits are dropped, range-dependent noise is added along
    the ray and a fraction of outliers (flying pixels along rays and points scattered
    around the mesh) is appended. `max_points` makes it cast only a uniform random subset
    of the pixels, about 1.3x max_points hits in all (for callers that subsample anyway);
    n_hits is then estimated (hits / fraction of pixels cast).

    Returns points (N,3) float64 and info: {"sensor_index" (N,) int16,
    "primitive_ids" (N,) int64 (-1 for outliers), "outlier" (N,) bool,
    "n_rays" int (cast), "n_hits" int (rays hitting at full resolution, before dropout), "n_points" int}.
    """
    sensor = get_sensor(sensor)
    V, F = _check_mesh(V, F)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    import open3d as o3d
    scene = _make_scene(V, F)
    lo, hi = V.min(axis=0), V.max(axis=0)
    pts_all, sidx_all, prim_all, out_all = [], [], [], []
    n_rays = n_hits = 0
    # (sensor index, t, R, window) of every sensor that may see the mesh
    views = []
    for s, pose in enumerate(poses):
        R, t = pose[:3, :3], pose[:3, 3]
        if sensor.kind == "pinhole":
            win = _pinhole_window(sensor, (V - t) @ R) if window else (0, sensor.width, 0, sensor.height)
        else:
            win = _spherical_window(sensor, (V - t) @ R if window else None)
        if win is not None:
            views.append((s, t, R, win))

    def cast(t, R, d_cam):
        rays = np.empty((len(d_cam), 6), dtype=np.float32)
        rays[:, :3] = t
        np.matmul(d_cam, R.T.astype(np.float32), out=rays[:, 3:])
        hit = scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=nthreads)
        rng_t = hit["t_hit"].numpy()
        idx = np.flatnonzero((rng_t >= sensor.min_range) & (rng_t <= sensor.max_range))  # inf fails
        return rays, hit, idx

    # With max_points, a pre-pass on every 4th row and column estimates the number of
    # hits; then only a uniform random subset of the pixels is cast. Thinning rays
    # uniformly gives the same distribution as thinning hits, and it commutes with the
    # independent per-point dropout and noise below; 1.3x leaves room for the dropout.
    keep_frac = 1.0
    n_cells = [(w[1] - w[0]) * (w[3] - w[2]) for _s, _t, _R, w in views]
    if max_points and views:
        step = 4
        est = []
        for (s, t, R, win), n in zip(views, n_cells):
            d_c = _window_dirs(sensor, win, step=step)
            n_rays += len(d_c)
            est.append(len(cast(t, R, d_c)[2]) * n / max(len(d_c), 1))
        n_est = float(sum(est))
        if n_est > 1.3 * max_points:
            keep_frac = 1.3 * max_points / n_est
    casts = []
    for (s, t, R, win), n in zip(views, n_cells):
        if keep_frac < 0.5:
            flat = np.sort(rng.choice(n, size=rng.binomial(n, keep_frac), replace=False))
            d_cam = _window_dirs(sensor, win, flat)
        else:
            d_cam = _window_dirs(sensor, win)
        rays, hit, idx = cast(t, R, d_cam)
        n_rays += len(rays)
        n_hits += int(round(len(idx) / keep_frac)) if keep_frac < 0.5 else len(idx)
        if len(idx):
            casts.append((s, t, d_cam, rays, hit, idx))
    if keep_frac >= 0.5:
        keep_frac = min(1.0, 1.3 * max_points / max(n_hits, 1)) if max_points else 1.0
    else:
        keep_frac = 1.0
    for s, t, d_cam, rays, hit, idx in casts:
        rng_t = hit["t_hit"].numpy()
        if keep_frac < 1.0:
            idx = idx[rng.random(len(idx)) < keep_frac]
        r = rng_t[idx].astype(np.float64)
        d = rays[idx, 3:].astype(np.float64)
        prim = hit["primitive_ids"].numpy()[idx].astype(np.int64)
        if grazing:
            nrm = hit["primitive_normals"].numpy()[idx]
            cosang = np.abs(np.einsum("ij,ij->i", nrm, d.astype(np.float32)))
            ang = np.degrees(np.arccos(np.minimum(cosang, 1.0)))
            # drop probability rises linearly with the incidence angle: 0 at grazing_deg, 1 at grazing_max_deg
            p_drop = np.clip((ang - sensor.grazing_deg) / (sensor.grazing_max_deg - sensor.grazing_deg), 0, 1)
            keep = rng.random(len(idx)) >= p_drop
            idx, r, d, prim = idx[keep], r[keep], d[keep], prim[keep]
        if noise and len(idx):
            if sensor.kind == "pinhole":
                z = r * d_cam[idx, 2]  # depth along the optical axis
                r = r * (z + rng.normal(0.0, 1.0, len(z)) * sensor.sigma(z)) / z
            else:
                r = r + rng.normal(0.0, 1.0, len(r)) * sensor.sigma(r)
        pts, prim, outl = _with_outliers(t + d * r[:, None], prim, t, d, r, (lo, hi),
                                         sensor.outlier_fraction if outliers else 0.0, rng)
        pts_all.append(pts)
        prim_all.append(prim)
        out_all.append(outl)
        sidx_all.append(np.full(len(pts), s, dtype=np.int16))
    if pts_all:
        points = np.concatenate(pts_all)
        info = {"sensor_index": np.concatenate(sidx_all), "primitive_ids": np.concatenate(prim_all),
                "outlier": np.concatenate(out_all)}
    else:
        points = np.empty((0, 3))
        info = {"sensor_index": np.empty(0, np.int16), "primitive_ids": np.empty(0, np.int64),
                "outlier": np.empty(0, bool)}
    info.update(n_rays=n_rays, n_hits=n_hits, n_points=len(points))
    return points, info


def hpr_scan(points_full, camera_positions, rng: np.random.Generator, *, radius_factor: float = 100.0,
             sensor: str | Sensor | None = "kinect", outliers: bool = True) -> tuple[np.ndarray, dict]:
    """The paper's as-scanned variant: hidden point removal (Katz et al. 2007) from each camera.

    points_full (N,3): dense surface samples; camera_positions (s,3). A point is kept
    if some camera sees it; if `sensor` is given, its noise model is applied along the
    line of sight of the nearest seeing camera and its outlier fraction is appended.
    Returns points (M,3) float64 and info {"visible_indices" (M',) int64, "n_points"}.
    """
    import open3d as o3d
    pts = np.asarray(points_full, dtype=np.float64)
    cams = np.asarray(camera_positions, dtype=np.float64).reshape(-1, 3)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 4:
        raise ScanToCADError("hidden point removal needs at least 4 points (N,3)")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    diameter = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    owner = np.full(len(pts), -1, dtype=np.int64)
    for c_i, cam in enumerate(cams):
        radius = diameter * radius_factor + float(np.linalg.norm(cam - pts.mean(axis=0))) * radius_factor
        _, vis = pcd.hidden_point_removal(cam, radius)
        vis = np.asarray(vis, dtype=np.int64)
        vis = vis[owner[vis] < 0]
        owner[vis] = c_i
    visible = np.flatnonzero(owner >= 0)
    out = pts[visible].copy()
    if sensor is not None and len(out):
        sensor = get_sensor(sensor)
        ray = out - cams[owner[visible]]
        dist = np.linalg.norm(ray, axis=1)
        out += ray / dist[:, None] * (rng.normal(0.0, 1.0, len(out)) * sensor.sigma(dist))[:, None]
        n_out = int(round(sensor.outlier_fraction * len(out))) if outliers else 0
        if n_out:
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            out = np.concatenate([out, rng.uniform(lo - 0.15, hi + 0.15, (n_out, 3))])
    return out, {"visible_indices": visible, "n_points": len(out)}


def resample(points, n: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """Exactly n points: without replacement if there are enough, else all of them plus
    random repeats. Returns (points (n,3), real count before resampling)."""
    points = np.asarray(points)
    m = len(points)
    if m == 0:
        raise ScanToCADError("The scan has no points to sample from")
    if m >= n:
        idx = rng.choice(m, size=n, replace=False)
    else:
        idx = np.concatenate([rng.permutation(m), rng.integers(0, m, n - m)])
    return points[idx], m


def mesh_bounds(V) -> tuple[np.ndarray, np.ndarray]:
    V = np.asarray(V, dtype=np.float64)
    return V.min(axis=0), V.max(axis=0)


__all__: Sequence[str] = ["Sensor", "SENSORS", "get_sensor", "sample_surface", "look_at",
                          "random_sensor_poses", "scan_mesh", "hpr_scan", "resample", "mesh_bounds"]


# ---------------------------------------------------------------- depth frames and fused (TSDF) scans
#: Kinect v1 depth from disparity: z = b f / d, the disparity d in steps of 1/8 pixel
#: (baseline b 7.5 cm, focal f 580 px): the depth step grows with z^2 (3 mm at 1 m, 2.6 cm at 3 m).
_KINECT_BF = 0.075 * 580.0
_KINECT_DISPARITY_STEP = 1.0 / 8.0


def kinect_quantise(z) -> np.ndarray:
    """Depth (m) rounded to the Kinect v1's disparity steps (coarser with range); 0 stays 0."""
    z = np.asarray(z, dtype=np.float64)
    out = np.zeros_like(z)
    ok = z > 0
    disp = np.round(_KINECT_BF / z[ok] / _KINECT_DISPARITY_STEP) * _KINECT_DISPARITY_STEP
    out[ok] = np.where(disp > 0, _KINECT_BF / np.maximum(disp, 1e-9), 0.0)
    return out


def depth_image(V, F, pose, sensor: str | Sensor, rng: np.random.Generator, *, noise: bool = True,
                quantise: bool = False, grazing: bool = True, scene=None) -> np.ndarray:
    """One pinhole sensor's depth frame of a mesh: (height, width) float32 depth along the
    optical axis (m), 0 where nothing is hit within the sensor's range (or the hit was dropped
    as grazing). Noise sigma(z) along the axis as scan_mesh adds it; `quantise`: Kinect v1
    disparity steps (kinect_quantise). `scene`: a RaycastingScene of (V, F) to reuse."""
    import open3d as o3d

    sensor = get_sensor(sensor)
    if sensor.kind != "pinhole":
        raise ScanToCADError(f"depth_image needs a pinhole sensor, '{sensor.name}' is {sensor.kind}")
    if scene is None:
        V, F = _check_mesh(V, F)
        scene = _make_scene(V, F)
    pose = np.asarray(pose, dtype=np.float64)
    R, t = pose[:3, :3], pose[:3, 3]
    d_cam = _pinhole_grid(sensor).reshape(-1, 3)
    rays = np.empty((len(d_cam), 6), dtype=np.float32)
    rays[:, :3] = t
    np.matmul(d_cam, R.T.astype(np.float32), out=rays[:, 3:])
    hit = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    r = hit["t_hit"].numpy().astype(np.float64)
    z = r * d_cam[:, 2]
    ok = np.isfinite(r) & (r >= sensor.min_range) & (r <= sensor.max_range)
    if grazing:
        nrm = hit["primitive_normals"].numpy()
        cosang = np.abs(np.einsum("ij,ij->i", nrm, rays[:, 3:]))
        ang = np.degrees(np.arccos(np.minimum(cosang, 1.0)))
        p_drop = np.clip((ang - sensor.grazing_deg) / (sensor.grazing_max_deg - sensor.grazing_deg), 0, 1)
        ok &= rng.random(len(r)) >= p_drop
    z = np.where(ok, z, 0.0)
    if noise:
        z = np.where(ok, z + rng.normal(0.0, 1.0, len(z)) * sensor.sigma(z), 0.0)
    if quantise:
        z = kinect_quantise(z)
    return z.reshape(sensor.height, sensor.width).astype(np.float32)


def fused_scan(V, F, poses, sensor: str | Sensor, rng: np.random.Generator, *, voxel: float = 0.015,
               sdf_trunc: float | None = None, depth_trunc: float = 4.0, noise: bool = True,
               quantise: bool = True, bounds=None) -> tuple[np.ndarray, dict]:
    """A fused RGB-D reconstruction as capture apps make it: every pose's depth frame
    (depth_image) integrated into a TSDF volume, then the extracted mesh's vertices as the
    cloud (smooth, with holes where no view saw the surface).

    open3d's ScalableTSDFVolume is tried first; where it integrates nothing (the open3d
    0.20 CPU wheel of this project's environment extracts an empty mesh from it, even for
    a flat wall at 1.5 m) a UniformTSDFVolume over the cube `bounds` ((lo (3,), hi (3,)),
    default the mesh's box) is used, and only what lies in that cube is fused.

    Returns points (N,3) float64 and info {"n_views", "n_points", "triangles" (M,3) int64,
    "volume": "scalable" or "uniform"}."""
    import open3d as o3d

    sensor = get_sensor(sensor)
    V, F = _check_mesh(V, F)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    scene = _make_scene(V, F)
    f = sensor.focal
    intr = o3d.camera.PinholeCameraIntrinsic(sensor.width, sensor.height, f, f,
                                             0.5 * sensor.width - 0.5, 0.5 * sensor.height - 0.5)
    integ = o3d.pipelines.integration
    trunc = sdf_trunc or 4.0 * voxel
    grey = o3d.geometry.Image(np.full((sensor.height, sensor.width, 3), 128, np.uint8))
    frames = []
    for pose in poses:
        depth = depth_image(V, F, pose, sensor, rng, noise=noise, quantise=quantise, scene=scene)
        frames.append(o3d.geometry.RGBDImage.create_from_color_and_depth(
            grey, o3d.geometry.Image(depth), depth_scale=1.0, depth_trunc=depth_trunc,
            convert_rgb_to_intensity=False))

    def fuse(vol):
        for rgbd, pose in zip(frames, poses):
            vol.integrate(rgbd, intr, np.linalg.inv(pose))
        return vol.extract_triangle_mesh()

    kind = "scalable"
    mesh = fuse(integ.ScalableTSDFVolume(voxel_length=voxel, sdf_trunc=trunc,
                                         color_type=integ.TSDFVolumeColorType.NoColor))
    if len(mesh.vertices) == 0:
        kind = "uniform"
        lo, hi = (V.min(axis=0), V.max(axis=0)) if bounds is None else \
            (np.asarray(bounds[0], np.float64), np.asarray(bounds[1], np.float64))
        length = float(np.max(hi - lo)) + 2.0 * trunc
        res = max(8, int(np.ceil(length / voxel)))
        mesh = fuse(integ.UniformTSDFVolume(length=res * voxel, resolution=res, sdf_trunc=trunc,
                                            color_type=integ.TSDFVolumeColorType.NoColor,
                                            origin=(lo - trunc).reshape(3, 1)))
    pts = np.asarray(mesh.vertices, dtype=np.float64)
    return pts, {"n_views": len(poses), "n_points": len(pts), "volume": kind,
                 "triangles": np.asarray(mesh.triangles, dtype=np.int64)}


__all__ = list(__all__) + ["kinect_quantise", "depth_image", "fused_scan"]


# ---------------------------------------------------------------- sensor realism (generate --realism)
#: What scan_frames can model beyond scan_mesh's noise, grazing dropout and outliers.
REALISM = ("quantise", "flying", "dropout")
_EDGE_JUMP = 0.05     # a depth step (m, or 3% of the depth if more) that makes a depth edge
_FLYING_SHARE = 0.3   # share of the background pixels at an edge that return a mixed depth (~4% of a frame's points)
_DARK_SHARE, _GLOSSY_SHARE = 0.15, 0.15  # share of a mesh's parts that are dark / glossy


def part_materials(V, F, rng: np.random.Generator) -> np.ndarray:
    """Per face 0 (matte), 1 (dark) or 2 (glossy), drawn per connected part of the mesh (a
    leg, a top), as a real piece has black metal legs or a varnished top."""
    from .variation import parts_of

    V, F = _check_mesh(V, F)
    mat = np.zeros(len(F), np.int8)
    for p in parts_of(V, F):
        u = rng.random()
        mat[p] = 1 if u < _DARK_SHARE else 2 if u < _DARK_SHARE + _GLOSSY_SHARE else 0
    return mat


def _material_drop(mat, z, ang, rng) -> np.ndarray:
    """Which hits a dark or glossy surface loses: dark ones return too little light, more so
    with range (20% at 1 m, 50% at 2 m, 80% at 3 m); glossy ones mirror the projector's
    pattern away near normal incidence (under 20 deg: 90%) and at grazing angles (over 60 deg: 50%)."""
    p = np.zeros(len(z))
    dark, glossy = mat == 1, mat == 2
    p[dark] = np.clip(0.3 * z[dark] - 0.1, 0.05, 0.9)
    p[glossy] = np.where(ang[glossy] < 20.0, 0.9, np.where(ang[glossy] > 60.0, 0.5, 0.05))
    return rng.random(len(z)) < p


def _flying_pixels(z: np.ndarray, background: np.ndarray, rng: np.random.Generator,
                   share: float = _FLYING_SHARE) -> tuple[np.ndarray, np.ndarray]:
    """Kinect-style flying pixels: a pixel beside a depth edge, on its far side (a farther
    surface, or nothing), returns with probability `share` a depth between the edge's
    near surface and its own: its hit, else its `background` depth (the floor behind), else
    0.2-1 m behind. z, background (h, w) depth, 0 = none -> (z with them, their mask)."""
    near = np.zeros_like(z)
    h, w = z.shape
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb = np.zeros_like(z)  # the neighbour's depth at each pixel
        nb[max(dy, 0):h + min(dy, 0), max(dx, 0):w + min(dx, 0)] = \
            z[max(-dy, 0):h + min(-dy, 0), max(-dx, 0):w + min(-dx, 0)]
        edge = (nb > 0) & ((z == 0) | (z - nb > np.maximum(_EDGE_JUMP, 0.03 * nb)))
        near = np.where(edge & ((near == 0) | (nb < near)), nb, near)
    fly = (near > 0) & (rng.random(z.shape) < share)
    far = np.where(z > 0, z, np.where(background > near, background, near + rng.uniform(0.2, 1.0, z.shape)))
    u = rng.uniform(0.05, 0.95, z.shape)
    return np.where(fly, near + u * (far - near), z), fly


def scan_frames(V, F, poses, sensor: str | Sensor, rng: np.random.Generator, *,
                realism: Sequence[str] = REALISM, materials: np.ndarray | None = None,
                floor_z: float | None = 0.0, max_points: int | None = None,
                nthreads: int = 0) -> tuple[np.ndarray, dict]:
    """Depth frames of a mesh from each pose, as a Kinect v1 makes them, back-projected to points.

    Like scan_mesh (range-dependent noise along the optical axis, grazing dropout, 1%
    scattered outliers) but frame by frame, so that the effects of neighbouring pixels exist:
    `realism` any of REALISM: "quantise" the depth to the Kinect v1 disparity steps
    (kinect_quantise), "flying" pixels at depth edges (_flying_pixels), "dropout" of hits on dark
    and glossy parts (`materials` per face, part_materials by default). Each frame is the
    pixel window the mesh projects to; with `max_points` it is cast at every k-th row and
    column (a coarser sensor of the same view) so that about 1.3 x max_points hits remain.
    `floor_z`: the height of the floor behind the mesh (an object sample stands on z = 0; the
    floor itself is not returned), where flying pixels beside the mesh end; None: nothing.

    Returns points (N,3) float64 world coordinates and info {"sensor_index" (N,) int16,
    "outlier" (N,) bool (flying pixels and scattered points), "n_hits", "n_points", "stride"}.
    """
    import open3d as o3d

    sensor = get_sensor(sensor)
    if sensor.kind != "pinhole":
        raise ScanToCADError(f"Sensor realism (quantise, flying pixels, dropouts) needs a depth camera; "
                             f"'{sensor.name}' is a {sensor.kind} scanner")
    unknown = sorted(set(realism) - set(REALISM))
    if unknown:
        raise ScanToCADError(f"Unknown sensor realism {', '.join(unknown)}; choose from {', '.join(REALISM)}")
    V, F = _check_mesh(V, F)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if "dropout" in realism and materials is None:
        materials = part_materials(V, F, rng)
    scene = _make_scene(V, F)
    lo, hi = V.min(axis=0), V.max(axis=0)
    views = []
    for s, pose in enumerate(poses):
        win = _pinhole_window(sensor, (V - pose[:3, 3]) @ pose[:3, :3])
        if win is not None:
            views.append((s, pose, (max(win[0] - 2, 0), min(win[1] + 2, sensor.width),
                                    max(win[2] - 2, 0), min(win[3] + 2, sensor.height))))

    def cast(pose, win, step):
        d_cam = _pinhole_grid(sensor)[win[2]:win[3]:step, win[0]:win[1]:step]
        rays = np.empty(d_cam.shape[:2] + (6,), dtype=np.float32)
        rays[..., :3] = pose[:3, 3]
        np.matmul(d_cam, pose[:3, :3].T.astype(np.float32), out=rays[..., 3:])
        return d_cam, rays, scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=nthreads)

    stride = 1
    if max_points and views:
        n_est = sum(np.isfinite(cast(p, w, 4)[2]["t_hit"].numpy()).sum() * 16 for _s, p, w in views)
        stride = max(1, int(np.sqrt(n_est / (1.3 * max_points))))
    pts_all, sidx_all, out_all, n_hits = [], [], [], 0
    for s, pose, win in views:
        d_cam, rays, hit = cast(pose, win, stride)
        r = hit["t_hit"].numpy().astype(np.float64)
        ok = np.isfinite(r) & (r >= sensor.min_range) & (r <= sensor.max_range)
        n_hits += int(ok.sum())
        z = np.where(ok, r * d_cam[..., 2], 0.0)
        cosang = np.abs(np.einsum("...i,...i->...", hit["primitive_normals"].numpy(), rays[..., 3:]))
        ang = np.degrees(np.arccos(np.minimum(cosang, 1.0)))
        p_drop = np.clip((ang - sensor.grazing_deg) / (sensor.grazing_max_deg - sensor.grazing_deg), 0, 1)
        ok &= rng.random(z.shape) >= p_drop
        if "dropout" in realism:
            prim = hit["primitive_ids"].numpy()
            sel = np.flatnonzero(ok)
            lost = _material_drop(materials[prim.ravel()[sel].astype(np.int64)], z.ravel()[sel], ang.ravel()[sel], rng)
            ok.ravel()[sel[lost]] = False
        z = np.where(ok, z + rng.normal(0.0, 1.0, z.shape) * sensor.sigma(z), 0.0)
        fly = np.zeros(z.shape, bool)
        if "flying" in realism:
            bg = np.zeros(z.shape)
            if floor_z is not None:  # depth of the floor plane along each downward ray
                down = rays[..., 5] < -1e-6
                t_floor = (floor_z - pose[2, 3]) / np.where(down, rays[..., 5], -1.0)
                bg = np.where(down & (t_floor > 0) & (t_floor <= sensor.max_range), t_floor * d_cam[..., 2], 0.0)
            # a coarser grid's edge pixel stands for `stride` pixels across the edge, one of them flying
            z, fly = _flying_pixels(np.where(z > 0, z, 0.0), bg, rng, _FLYING_SHARE / stride)
        if "quantise" in realism:
            z = kinect_quantise(z)
        keep = z > 0
        cam = d_cam[keep].astype(np.float64) * (z[keep] / d_cam[keep][:, 2])[:, None]
        pts = cam @ pose[:3, :3].T + pose[:3, 3]
        n_out = int(round(0.5 * sensor.outlier_fraction * len(pts)))
        pts = np.concatenate([pts, rng.uniform(lo - 0.15, hi + 0.15, (n_out, 3))])
        pts_all.append(pts)
        out_all.append(np.concatenate([fly[keep], np.ones(n_out, bool)]))
        sidx_all.append(np.full(len(pts), s, dtype=np.int16))
    if pts_all:
        points = np.concatenate(pts_all)
        info = {"sensor_index": np.concatenate(sidx_all), "outlier": np.concatenate(out_all)}
    else:
        points = np.empty((0, 3))
        info = {"sensor_index": np.empty(0, np.int16), "outlier": np.empty(0, bool)}
    info.update(n_hits=n_hits, n_points=len(points), stride=stride)
    return points, info


def to_camera(points, pose) -> np.ndarray:
    """World points (N,3) in the camera's own axes (x right, y down, z forward) of pose (4,4)."""
    pose = np.asarray(pose, dtype=np.float64)
    return (np.asarray(points, dtype=np.float64) - pose[:3, 3]) @ pose[:3, :3]


__all__ = list(__all__) + ["REALISM", "part_materials", "scan_frames", "to_camera"]
