"""Placing and refining a template mesh on its cluster of scan points (no bpy).

Frames: the *levelled* frame has the floor at z = 0 and z up; template space
is the same up to a pose (yaw about z + translation in x, y), because
templates stand on z = 0 and objects stand on the floor. A pose is
``(yaw_rad, tx, ty)``; ``pose_matrix`` turns it into the 4x4 template ->
levelled transform.
"""
from __future__ import annotations

import contextlib
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import open3d as o3d
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from .errors import Cancelled, ScanToCADError

Evaluate = Callable[[str, np.ndarray], tuple[np.ndarray, np.ndarray]]


def pose_matrix(yaw: float, tx: float, ty: float, tz: float = 0.0) -> np.ndarray:
    """(4, 4) float64 template -> levelled transform: rotation `yaw` (rad) about z, then translation."""
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = (tx, ty, tz)
    return m


def to_template(points: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """points (N, 3) levelled -> (N, 3) template space, for pose (yaw, tx, ty)."""
    yaw, tx, ty = pose
    c, s = math.cos(yaw), math.sin(yaw)
    x = points[:, 0] - tx
    y = points[:, 1] - ty
    return np.column_stack((c * x + s * y, -s * x + c * y, points[:, 2]))


def check_mesh(V: np.ndarray, F: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Validate an evaluated template mesh: V (n, 3) finite, F (m, 3) indices into V."""
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise ScanToCADError(f"The template {what} evaluated to an empty or malformed mesh")
    if not np.isfinite(V).all() or F.min() < 0 or F.max() >= len(V):
        raise ScanToCADError(f"The template {what} evaluated to an invalid mesh (NaN or bad faces)")
    return V, F.astype(np.int32, copy=False)


def sample_surface(V: np.ndarray, F: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted surface samples of a triangle mesh.

    With a fixed seed and a fixed topology the samples move continuously with
    the vertices, which keeps the refinement's objective smooth.
    V: (n, 3), F: (m, 3). Returns points (n, 3) float64 and unit normals (n, 3).
    """
    rng = np.random.default_rng(seed)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    total = area.sum()
    if total <= 0:
        raise ScanToCADError("The template mesh has no surface area")
    cdf = np.cumsum(area) / total
    tri = np.minimum(np.searchsorted(cdf, rng.random(n)), len(F) - 1)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    w0, w1, w2 = 1 - r1, r1 * (1 - r2), r1 * r2
    pts = w0[:, None] * a[tri] + w1[:, None] * b[tri] + w2[:, None] * c[tri]
    nrm = cross[tri] / np.maximum(area[tri], 1e-300)[:, None]
    return pts, nrm


def triangle_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(m,) areas of the triangles F (m, 3) of vertices V (n, 3)."""
    return 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)


def surface_recipe(V: np.ndarray, F: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted choice of n sample sites: triangle ids (n,) and barycentric weights (n, 3)."""
    rng = np.random.default_rng(seed)
    area = triangle_areas(V, F)
    if area.sum() <= 0:
        raise ScanToCADError("The template mesh has no surface area")
    tri = np.minimum(np.searchsorted(np.cumsum(area) / area.sum(), rng.random(n)), len(F) - 1)
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    return tri, np.column_stack((1 - r1, r1 * (1 - r2), r1 * r2))


class MeshDistance:
    """Unsigned point-to-mesh distances through open3d's RaycastingScene."""

    def __init__(self, V: np.ndarray, F: np.ndarray):
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(V, dtype=np.float32)),
                                 o3d.core.Tensor(np.ascontiguousarray(F, dtype=np.uint32)))

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """points (N, 3) in the mesh's frame -> (N,) float64 distances (m)."""
        if len(points) == 0:
            return np.zeros(0)
        q = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
        return self.scene.compute_distance(q).numpy().astype(np.float64)


@dataclass
class Placement:
    """Result of the rigid alignment: pose (yaw rad, tx, ty) template -> levelled."""
    yaw: float
    tx: float
    ty: float
    rmse: float      # RMS distance of the inlier points (m)
    fitness: float   # fraction of cluster points within the inlier distance
    score: float     # mean truncated distance (m), lower is better

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.yaw, self.tx, self.ty)


def fit_quality(d: np.ndarray, inlier_distance: float, truncate: float) -> tuple[float, float, float]:
    """(rmse over inliers, fitness, mean truncated distance) of distances d (N,)."""
    inl = d < inlier_distance
    fitness = float(inl.mean()) if len(d) else 0.0
    rmse = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")
    return rmse, fitness, float(np.mean(np.minimum(d, truncate)))


def yaw_starts(n_starts: int, yaw_symmetry: int) -> np.ndarray:
    """Start yaws (rad) spread over one symmetry period (0 = round: a quarter turn)."""
    period = 2 * math.pi / yaw_symmetry if yaw_symmetry > 0 else math.pi / 2
    n = max(2, int(math.ceil(n_starts * period / (2 * math.pi))))
    return np.arange(n) * period / n


@contextlib.contextmanager
def _open3d_threads(n: int):
    """open3d's parallel loops limited to n threads inside the block. Its ICP sums its
    normal equations on several threads in no fixed order: the same input gave 30
    different transforms in 30 runs (1e-16 apart, but amplified through the iterations
    into placements and kept or rejected classes that changed from run to run). On
    one thread it is the same every time."""
    old = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(n)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(old)


def place_by_icp(cluster: np.ndarray, V: np.ndarray, F: np.ndarray, yaw_symmetry: int = 1,
                 n_starts: int = 8, coarse_distance: float = 0.15, fine_distance: float = 0.04,
                 inlier_distance: float = 0.03, n_samples: int = 4000, max_points: int = 1500,
                 seed: int = 0, cancel: Callable[[], bool] | None = None) -> Placement:
    """Align a template mesh to its cluster by point-to-plane ICP from several yaw starts.

    cluster: (N, 3) levelled points of one object; V, F: template mesh (template space).
    The ICP result is projected back onto yaw + (x, y) translation (objects
    stand on the floor) and scored by true point-to-mesh distances; the best
    start wins (ICP runs on at most max_points of the cluster, the coarse starts on a
    third of those). Returns a Placement: `coarse_placement(...).polish()`.
    """
    return coarse_placement(cluster, V, F, yaw_symmetry, n_starts, coarse_distance, fine_distance,
                            inlier_distance, n_samples, max_points, seed, cancel).polish()


class CoarsePlacement:
    """The first stage of place_by_icp: every yaw start run coarsely and ranked. `score`
    is the best start's (mean truncated distance on the ranking subset, m: a cheap
    estimate of the final score, used to choose which of several templates to finish);
    polish() runs the fine ICP from the two best starts and returns the Placement."""

    def __init__(self, score: float, finish: Callable[[], Placement]):
        self.score = score
        self._finish = finish

    def polish(self) -> Placement:
        return self._finish()


def coarse_placement(cluster: np.ndarray, V: np.ndarray, F: np.ndarray, yaw_symmetry: int = 1,
                     n_starts: int = 8, coarse_distance: float = 0.15, fine_distance: float = 0.04,
                     inlier_distance: float = 0.03, n_samples: int = 4000, max_points: int = 1500,
                     seed: int = 0, cancel: Callable[[], bool] | None = None) -> CoarsePlacement:
    """The coarse stage of place_by_icp (same arguments): CoarsePlacement."""
    if len(cluster) > max_points:
        rng = np.random.default_rng(seed)
        cluster = cluster[rng.choice(len(cluster), max_points, replace=False)]
    samples, normals = sample_surface(V, F, n_samples, seed)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(samples))
    target.normals = o3d.utility.Vector3dVector(normals)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cluster))
    dist = MeshDistance(V, F)
    centre = 0.5 * (cluster[:, :2].min(0) + cluster[:, :2].max(0))
    est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    crit = o3d.pipelines.registration.ICPConvergenceCriteria

    # The coarse starts are ranked on a third of the points (enough to tell a right
    # start from a wrong one); the polished ones are scored on all of them.
    n_score = max(200, len(cluster) // 3)
    scoring = cluster if n_score >= len(cluster) else \
        cluster[np.random.default_rng(seed + 1).choice(len(cluster), n_score, replace=False)]

    # The coarse starts also run their ICP on that third: a start is only ranked there.
    coarse_source = source if scoring is cluster else o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scoring))

    def run(T, max_d, iters, pts=cluster, src=source):
        T = o3d.pipelines.registration.registration_icp(src, target, max_d, T, est,
                                                        crit(max_iteration=iters)).transformation
        M = np.linalg.inv(T)  # template -> levelled
        pose = (math.atan2(M[1, 0], M[0, 0]), float(M[0, 3]), float(M[1, 3]))
        d = dist(to_template(pts, pose))
        # Re-derive the levelled -> template transform from the projected pose.
        return np.linalg.inv(pose_matrix(*pose)), pose, fit_quality(d, inlier_distance, 2 * coarse_distance)

    # Each ICP runs on one open3d thread (the same result every time, see _open3d_threads)
    # and the starts two at a time on Python threads (open3d lets go of the GIL); the
    # results are taken in start order, so the outcome does not depend on the timing.
    dist(cluster[:1])  # builds the distance scene before the threads share it
    if cancel is not None and cancel():
        raise Cancelled()
    inits = [np.linalg.inv(pose_matrix(yaw0, centre[0], centre[1]))  # levelled -> template
             for yaw0 in yaw_starts(n_starts, yaw_symmetry)]
    with _open3d_threads(1), ThreadPoolExecutor(max_workers=2) as pool:
        coarse = list(pool.map(lambda T0: run(T0, coarse_distance, 15, scoring, coarse_source), inits))
    coarse.sort(key=lambda r: r[2][2])

    def finish() -> Placement:
        if cancel is not None and cancel():
            raise Cancelled()
        # only the two most promising starts are polished
        with _open3d_threads(1), ThreadPoolExecutor(max_workers=2) as pool:
            fine = list(pool.map(lambda r: run(r[0], fine_distance, 25), coarse[:2]))
        best: Placement | None = None
        for _, pose, (rmse, fitness, score) in fine:
            if best is None or score < best.score:
                best = Placement(pose[0] % (2 * math.pi), pose[1], pose[2], rmse, fitness, score)
        assert best is not None
        return best

    return CoarsePlacement(float(coarse[0][2][2]), finish)


def place_at_yaw(cluster: np.ndarray, V: np.ndarray, F: np.ndarray, yaw: float, xy: Sequence[float],
                 coarse_distance: float = 0.15, fine_distance: float = 0.04, inlier_distance: float = 0.03,
                 n_samples: int = 4000, max_points: int = 1500, iterations: int = 16,
                 seed: int = 0) -> Placement:
    """Place a template at a known yaw (rad): only the horizontal translation is solved,
    from `xy`, by point-to-plane steps (regularised towards point-to-point where the
    normals are vertical), the first half within coarse_distance, the rest within
    fine_distance. Scored like place_by_icp. For a template whose frame is measured
    on the cluster itself (the robot's square base), where a free ICP yaw would trade
    the base's alignment for the arm's."""
    if len(cluster) > max_points:
        cluster = cluster[np.random.default_rng(seed).choice(len(cluster), max_points, replace=False)]
    samples, normals = sample_surface(V, F, n_samples, seed)
    tree = cKDTree(samples)
    tx, ty = float(xy[0]), float(xy[1])
    c, s = math.cos(yaw), math.sin(yaw)
    lam = 0.05
    for it in range(iterations):
        max_d = coarse_distance if it < iterations // 2 else fine_distance
        q = to_template(cluster, (yaw, tx, ty))
        d, j = tree.query(q, distance_upper_bound=max_d)
        ok = np.isfinite(d)
        if ok.sum() < 10:
            break
        n, r = normals[j[ok]], q[ok] - samples[j[ok]]
        nr = np.einsum("ij,ij->i", n, r)
        A = n[:, :2].T @ n[:, :2] + lam * ok.sum() * np.eye(2)
        b = n[:, :2].T @ nr + lam * r[:, :2].sum(axis=0)
        u = -np.linalg.solve(A, b)                         # template-frame shift of the points
        dx, dy = -(c * u[0] - s * u[1]), -(s * u[0] + c * u[1])  # = the levelled translation change
        tx, ty = tx + dx, ty + dy
        if math.hypot(dx, dy) < 1e-4:
            break
    d = MeshDistance(V, F)(to_template(cluster, (yaw, tx, ty)))
    rmse, fitness, score = fit_quality(d, inlier_distance, 2 * coarse_distance)
    return Placement(yaw % (2 * math.pi), tx, ty, rmse, fitness, score)


@dataclass
class RefineResult:
    params: np.ndarray        # (k,) raw units, inside the registry ranges
    pose: tuple[float, float, float]
    mean_before: float        # mean point-to-mesh distance of the cluster points (m)
    mean_after: float
    n_evaluations: int
    improved: bool
    V: np.ndarray | None = None  # the result's mesh where improved (saves evaluating it again)
    F: np.ndarray | None = None
    gave_up: bool = False     # stopped early by `give_up`: the fit was not going to be kept
    n_searched: int = 0       # of n_evaluations, those of the global stage (refine_fit's search)


class _BudgetSpent(Exception):
    pass


class _GaveUp(_BudgetSpent):
    pass


def _coverage_distances(V, F, area, pose, recipe: dict, tree, n_mesh_samples: int, seed: int,
                        coverage_cap: float) -> np.ndarray:
    """The refinement's coverage term: distances (capped) from mesh surface samples, posed,
    to the cluster (tree), each weighted by how its triangle's area changed. The samples are
    fixed on the triangles of the first mesh (recipe, filled on the first call and whenever
    the face count changes), so the objective stays continuous in the parameters."""
    if recipe.get("n_faces") != len(F):
        tri, bary = surface_recipe(V, F, n_mesh_samples, seed)
        recipe.update(n_faces=len(F), tri=tri, bary=bary, area0=np.maximum(area[tri], 1e-12))
    tri, bary = recipe["tri"], recipe["bary"]
    samples = np.einsum("nk,nkd->nd", bary, V[F[tri]])
    w = area[tri] / recipe["area0"]
    lev = pose_matrix(*pose)
    # Beyond the cap every distance costs the cap: the search stops there (same result).
    d_mesh, _ = tree.query(samples @ lev[:3, :3].T + lev[:3, 3], k=1, distance_upper_bound=coverage_cap)
    return np.minimum(d_mesh, coverage_cap) * np.sqrt(w / w.mean())


_JAC_STEP = 0.005  # Jacobian step in the unknowns' units (normalised parameters; pose: 10 deg / 0.1 m)


def _same_vertices(V: np.ndarray, F: np.ndarray, V0: np.ndarray, F0: np.ndarray) -> bool:
    """Are V (triangulated as F) the vertices V0 of the mesh triangulated as F0, moved? The same
    count, and F0's triangles on V cover the same area as F's (a quad split along its other
    diagonal does; vertices renumbered, as some templates' corner fillets are, do not)."""
    if V.shape != V0.shape:
        return False
    a, a0 = triangle_areas(V, F).sum(), triangle_areas(V, F0).sum()
    return bool(abs(a0 - a) <= 1e-3 * a)


def _closest_links(mesh: dict, pose, pts: np.ndarray, recipe: dict, tree, coverage_cap: float) -> dict:
    """Where the objective's distances are measured at one point of the search: each scan
    point's closest triangle, barycentric weights and the unit direction from that closest
    point to it (the triangle's normal where it lies on the surface), and each coverage
    sample's nearest cluster point and direction (none within coverage_cap: `near` false)."""
    q_t = to_template(pts, pose)
    hit = mesh["dist"].scene.compute_closest_points(o3d.core.Tensor(np.ascontiguousarray(q_t, dtype=np.float32)))
    ids = hit["primitive_ids"].numpy().astype(np.int64)
    uv = hit["primitive_uvs"].numpy().astype(np.float64)
    bary = np.column_stack((1.0 - uv.sum(axis=1), uv))
    V, F = mesh["V"], mesh["F"]
    off = q_t - np.einsum("nk,nkd->nd", bary, V[F[ids]])
    d = np.linalg.norm(off, axis=1)
    normal = hit["primitive_normals"].numpy().astype(np.float64)
    direction = np.where(d[:, None] > 1e-9, off / np.maximum(d, 1e-300)[:, None], normal)
    lev = pose_matrix(*pose)
    samples = np.einsum("nk,nkd->nd", recipe["bary"], V[F[recipe["tri"]]]) @ lev[:3, :3].T + lev[:3, 3]
    dm, j = tree.query(samples, k=1, distance_upper_bound=coverage_cap)
    near = np.isfinite(dm)
    nn = np.zeros_like(samples)
    nn[near] = tree.data[j[near]]
    off_m = samples - nn
    len_m = np.linalg.norm(off_m, axis=1)
    direction_m = np.where((near & (len_m > 1e-9))[:, None], off_m / np.maximum(len_m, 1e-300)[:, None], 0.0)
    return {"ids": ids, "bary": bary, "dir": direction, "near": near, "nn": nn, "dir_m": direction_m}


def _held_distances(V, F, area, pose, pts: np.ndarray, link: dict, recipe: dict, coverage_cap: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The refinement's two distance terms linearised about `link` (point to plane): each
    scan point's offset from its held point on the triangles of V along the held direction,
    and the coverage term (weighted as _coverage_distances) from each mesh sample to its held
    cluster point along its held direction; exact where the links were taken, and their
    first derivatives are the objective's (the closest points are minimisers), free of the
    tangential slide of a held point that a point-to-point distance would add."""
    c = np.einsum("nk,nkd->nd", link["bary"], V[F[link["ids"]]])
    d_scan = np.einsum("nd,nd->n", to_template(pts, pose) - c, link["dir"])
    tri = recipe["tri"]
    lev = pose_matrix(*pose)
    samples = np.einsum("nk,nkd->nd", recipe["bary"], V[F[tri]]) @ lev[:3, :3].T + lev[:3, 3]
    d_mesh = np.where(link["near"], np.einsum("nd,nd->n", samples - link["nn"], link["dir_m"]), coverage_cap)
    w = area[tri] / recipe["area0"]
    return d_scan, np.minimum(d_mesh, coverage_cap) * np.sqrt(w / w.mean())


def refine_fit(cluster: np.ndarray, class_name: str, lows: np.ndarray, highs: np.ndarray,
               evaluate: Evaluate, params0: np.ndarray, pose0: tuple[float, float, float],
               max_evaluations: int = 150, n_points: int = 1500, n_mesh_samples: int = 800,
               robust_scale: float = 0.02, coverage_weight: float = 0.3, coverage_cap: float = 0.05,
               prior_weight: float = 0.05, seed: int = 0,
               cancel: Callable[[], bool] | None = None,
               yaw_tolerance: float | None = None,
               fixed: Sequence[int] = (), mean_before: float | None = None,
               give_up: Sequence[tuple[int, float]] = (), give_up_distance: float = 0.05,
               plateau: tuple[float, float] | None = None, held_jacobian: bool = False,
               vertex_jacobian_age: int = 1, jacobian_step: float | None = None,
               search: Sequence[int] = (), search_values: int = 5, search_evaluations: int = 0,
               search_starts: int = 1, search_margin: float = 0.0) -> RefineResult:
    """Adjust template parameters and pose to minimise the point-to-mesh distance.

    Objective (robust least squares, soft-L1 at `robust_scale` m): distances of
    the cluster points to the mesh, plus `coverage_weight` x distances of mesh
    surface samples to the cluster (capped at `coverage_cap` so unseen parts
    cost a constant, which stops the model from shrinking into the points),
    plus a weak pull towards the network's values (unobservable parameters stay
    where the network put them). Parameters stay inside [lows, highs]; with
    yaw_tolerance (rad) the yaw stays within that of pose0's. The parameters whose indices
    are in `fixed` keep their params0 values (ones the objective is known to pull the wrong
    way: ReconstructSettings.refine_fixed). mean_before: the start's mean deviation over
    `cluster`, where the caller has it (else it is computed).
    give_up: (evaluations n, share s) pairs: once n evaluations are spent, the search stops
    if none of them had at least the share s of the objective's cluster points within
    give_up_distance of the mesh (a fit that far off is not kept: it costs the search
    and is reported unidentified; ReconstructSettings.refine_give_up).
    plateau: (j, tol): the search also stops once the best objective has improved by less
    than the share tol over the last j Jacobians' worth of evaluations (j x (unknowns + 1);
    not before 20 evaluations): the rest of the budget would change the fit by little.
    held_jacobian: the Jacobian's columns with the closest points held (jacobian below: no
    distance query per column, steps of _JAC_STEP) instead of scipy's finite differences of
    the full objective; either way each column counts as one evaluation of the budget.
    search: indices of parameters the network estimates poorly, searched globally first
    (ReconstructSettings.refine_search): coordinate by coordinate over `search_values` values
    across each one's range, the others and the pose at the start, each point scored by this
    objective (prior included), until `search_evaluations` are spent or a pass changes nothing;
    the `search_starts` best points found (the start among them) are each refined locally with
    the full budget and the lowest objective wins. A point moves the search (or becomes a start)
    only where its objective is below (1 - search_margin) x the point it would replace (the start:
    many parameter sets fit a scan about as well, the network's is kept unless clearly worse).
    Off (the start only) where search is empty or search_evaluations is 0.
    cluster: (N, 3) levelled points. Returns the better of start and result.
    """
    rng = np.random.default_rng(seed)
    recipe: dict = {}
    pts = cluster if len(cluster) <= n_points else cluster[rng.choice(len(cluster), n_points, replace=False)]
    tree = cKDTree(cluster)
    span = np.maximum(highs - lows, 1e-9)
    u0 = np.clip((params0 - lows) / span, 0.0, 1.0)
    # Pose unknowns scaled so that one unit is 10 degrees / 0.1 m.
    pose_scale = np.array([math.radians(10.0), 0.1, 0.1])
    held = {int(j) for j in fixed}
    free = np.array([i for i in range(len(u0)) if i not in held], dtype=np.int64)
    x0 = np.concatenate([u0[free], np.asarray(pose0, dtype=np.float64) / pose_scale])
    k = len(free)
    lo = np.concatenate([np.zeros(k), np.full(3, -np.inf)])
    hi = np.concatenate([np.ones(k), np.full(3, np.inf)])
    if yaw_tolerance is not None:
        lo[k], hi[k] = x0[k] - yaw_tolerance / pose_scale[0], x0[k] + yaw_tolerance / pose_scale[0]
    state = {"n": 0, "best": None, "best_cost": np.inf, "share": 0.0}
    checks = {int(n): float(share) for n, share in give_up}
    mesh_cache: dict = {}
    best_costs: list[float] = []  # the best objective after each evaluation
    window = 0 if not plateau or plateau[0] <= 0 else max(1, int(round(plateau[0] * (len(x0) + 1))))
    tol = float(plateau[1]) if window else 0.0

    def unpack(x):
        u = u0.copy()
        u[free] = np.clip(x[:k], 0, 1)
        params = lows + u * span
        pose = tuple(float(v) for v in x[k:] * pose_scale)
        return params, pose

    def assemble(x, d_scan, d_mesh):
        return np.concatenate([d_scan / math.sqrt(len(pts)),
                               d_mesh * math.sqrt(coverage_weight / len(d_mesh)),
                               (x[:k] - u0[free]) * math.sqrt(prior_weight) * robust_scale])

    def spend(share):
        # one evaluation of the budget (a Jacobian column): give-up checks and the plateau
        if cancel is not None and cancel():
            raise Cancelled()
        if state["n"] >= max_evaluations:
            raise _BudgetSpent()
        state["n"] += 1
        state["share"] = max(state["share"], share)
        if state["n"] in checks and state["share"] < checks[state["n"]]:
            raise _GaveUp()
        best_costs.append(state["best_cost"])
        if plateaued():
            raise _BudgetSpent()

    def plateaued():
        n = len(best_costs)
        return bool(window) and n >= max(20, window + 1) and best_costs[-1] > (1.0 - tol) * best_costs[-1 - window]

    def residuals(x):
        if cancel is not None and cancel():
            raise Cancelled()
        if state["n"] >= max_evaluations:
            raise _BudgetSpent()
        state["n"] += 1
        r, cost, mesh, share = measure(x)
        if checks:
            state["share"] = max(state["share"], share)
        if cost < state["best_cost"]:
            state["best_cost"], state["best"], state["best_mesh"] = cost, x.copy(), mesh
        if state["n"] in checks and state["share"] < checks[state["n"]]:
            raise _GaveUp()
        best_costs.append(state["best_cost"])
        if plateaued():
            raise _BudgetSpent()  # a plateau: the best so far is the result
        return r

    def measure(x):
        # the objective at x: (residuals, cost, mesh, share of the points within give_up_distance)
        params, pose = unpack(x)
        key = params.tobytes()
        # The pose columns of a Jacobian reuse the mesh of the point it is taken at,
        # evaluated just before (its k parameter columns came between): k + 2 meshes kept.
        mesh = mesh_cache.pop(key, None)
        if mesh is None:
            V, F = check_mesh(*evaluate(class_name, params), class_name)
            mesh = {"V": V, "F": F, "dist": MeshDistance(V, F), "area": triangle_areas(V, F)}
        mesh_cache[key] = mesh  # most recent last
        while len(mesh_cache) > k + 2:
            mesh_cache.pop(next(iter(mesh_cache)))
        V, F, area = mesh["V"], mesh["F"], mesh["area"]
        d_scan = mesh["dist"](to_template(pts, pose))
        share = float(np.mean(d_scan < give_up_distance)) if checks else 0.0
        d_mesh = _coverage_distances(V, F, area, pose, recipe, tree, n_mesh_samples, seed, coverage_cap)
        r = assemble(x, d_scan, d_mesh)
        cost = float(np.sum(robust_scale ** 2 * 2 * (np.sqrt(1 + (r * math.sqrt(len(pts)) / robust_scale) ** 2) - 1)))
        return r, cost, mesh, share

    def coarse_starts() -> list[np.ndarray]:
        # The global stage (docstring, search): the search_starts best points of a coordinate grid.
        axes = sorted({int(np.searchsorted(free, j)) for j in search if int(j) in set(free.tolist())})
        if not axes or search_evaluations <= 0 or search_values < 2 or search_starts < 1:
            return [x0]
        grid = np.linspace(0.0, 1.0, int(search_values))
        scored = {}  # x's bytes -> (cost, order, x)

        def score(x):
            if cancel is not None and cancel():
                raise Cancelled()
            scored[x.tobytes()] = (measure(x)[1], len(scored), x)
            state["searched"] += 1

        score(x0.copy())
        cur = x0.copy()
        moved = True
        while moved and state["searched"] < search_evaluations:
            moved = False
            for a in axes:
                for v in grid:
                    y = cur.copy()
                    y[a] = v
                    if y.tobytes() not in scored and state["searched"] < search_evaluations:
                        score(y)
                c_best, _, best = min(scored.values(), key=lambda t: t[:2])
                if not np.array_equal(best, cur) and c_best < (1.0 - search_margin) * scored[cur.tobytes()][0]:
                    cur, moved = best.copy(), True
        bar = (1.0 - search_margin) * scored[x0.tobytes()][0]
        ranked = sorted((t for t in scored.values() if t[1] == 0 or t[0] < bar), key=lambda t: t[:2])
        return [t[2] for t in ranked[:int(search_starts)]]

    def jacobian(x):
        # Columns by forward differences of the distances linearised about this point's closest
        # points (_held_distances): one template evaluation per parameter column and no
        # distance query per column.
        params, pose = unpack(x)
        mesh = mesh_cache.get(params.tobytes())
        if mesh is None:
            V, F = check_mesh(*evaluate(class_name, params), class_name)
            mesh = {"V": V, "F": F, "dist": MeshDistance(V, F), "area": triangle_areas(V, F)}
        link = _closest_links(mesh, pose, pts, recipe, tree, coverage_cap)
        r_x = assemble(x, *_held_distances(mesh["V"], mesh["F"], mesh["area"], pose, pts, link, recipe,
                                           coverage_cap))
        J = np.empty((len(r_x), len(x)))
        step = _JAC_STEP if jacobian_step is None else jacobian_step
        # The template's vertex Jacobian dV/du, re-derived from k evaluations every
        # `vertex_jacobian_age`-th Jacobian (and where the topology changed), held between.
        held = state.get("dV")
        fresh = held is None or state["dV_age"] + 1 >= vertex_jacobian_age or held[0] != mesh["V"].shape
        if fresh:
            dV = np.zeros((k,) + mesh["V"].shape)
            state["dV"], state["dV_age"] = (mesh["V"].shape, dV), 0
        else:
            dV = held[1]
            state["dV_age"] += 1
        for j in range(len(x)):
            h = step if x[j] + step <= hi[j] else -step
            xj = x.copy()
            xj[j] += h
            params_j, pose_j = unpack(xj)
            m, same = mesh, True
            if j < k and (fresh or not np.isfinite(dV[j, 0, 0])):
                V, F = check_mesh(*evaluate(class_name, params_j), class_name)
                m, same = {"V": V, "F": F}, _same_vertices(V, F, mesh["V"], mesh["F"])
                dV[j] = (V - mesh["V"]) / h if same else np.nan
            elif j < k:  # the vertices moved along the held vertex Jacobian
                m = {"V": mesh["V"] + h * dV[j], "F": mesh["F"]}
            if same:  # the held points lie on this point's triangles, with the step's vertices
                d_scan, d_mesh = _held_distances(m["V"], mesh["F"], triangle_areas(m["V"], mesh["F"]), pose_j, pts,
                                                 link, recipe, coverage_cap)
            else:  # another topology: exact distances on a copy of the coverage recipe
                d_scan = MeshDistance(m["V"], m["F"])(to_template(pts, pose_j))
                d_mesh = _coverage_distances(m["V"], m["F"], triangle_areas(m["V"], m["F"]), pose_j, dict(recipe),
                                             tree, n_mesh_samples, seed, coverage_cap)
            J[:, j] = (assemble(xj, d_scan, d_mesh) - r_x) / h
            spend(float(np.mean(d_scan < give_up_distance)) if checks else 0.0)
        return J

    def mean_dev(params, pose):
        V, F = check_mesh(*evaluate(class_name, params), class_name)
        return float(MeshDistance(V, F)(to_template(cluster, pose)).mean()), V, F

    before = mean_dev(lows + u0 * span, tuple(pose0))[0] if mean_before is None else float(mean_before)
    state["searched"] = 0
    starts = coarse_starts()
    ends, spent, gave_up = [], 0, True  # each start's (best cost, order, best x, its mesh)
    for order, start in enumerate(starts):
        state.update(n=0, best=None, best_cost=np.inf, share=0.0)
        state.pop("dV", None)
        best_costs.clear()
        quit_early = False
        try:
            least_squares(residuals, start, jac=(lambda x: jacobian(x)) if held_jacobian else "2-point",
                          bounds=(lo, hi), method="trf", loss="soft_l1",
                          f_scale=robust_scale / math.sqrt(len(pts)), diff_step=0.02,
                          x_scale=1.0, max_nfev=max_evaluations)
        except _GaveUp:
            quit_early = True
        except _BudgetSpent:
            pass
        gave_up = gave_up and quit_early
        spent += state["n"]
        if state["best"] is not None:
            ends.append((state["best_cost"], order, state["best"], state["best_mesh"]))
    end = min(ends, key=lambda t: t[:2]) if ends else None
    x_best = end[2] if end is not None else x0
    params, pose = unpack(x_best)
    if end is not None:  # its mesh was kept: the same deviations without evaluating it again
        best = end[3]
        after, V, F = float(best["dist"](to_template(cluster, pose)).mean()), best["V"], best["F"]
    else:
        after, V, F = mean_dev(params, pose)
    n = spent + state["searched"] + (1 if mean_before is not None else 2)
    if after < before:
        return RefineResult(params, (pose[0] % (2 * math.pi), pose[1], pose[2]), before, after, n, True, V, F,
                            gave_up, state["searched"])
    return RefineResult(lows + u0 * span, tuple(pose0), before, before, n, False, gave_up=gave_up,
                        n_searched=state["searched"])
