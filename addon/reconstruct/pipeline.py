"""The reconstruction pipeline: scan points in, fitted parametric templates out (no bpy).

``reconstruct(points, models, evaluate, settings)`` runs, in order:
preprocess (voxel grid + statistical outliers) -> up direction and floor
(RANSAC planes; a camera-frame scan gets its up prior from the frame) ->
removal of the floor (a band that follows the local floor noise), of walls
(vertical planes found above furniture height, removed within 3 sigma of their
noise) and of ceilings -> sparse-point filter, DBSCAN, re-clustering of
oversized clusters, merging of fragments and floating parts -> size filters ->
one batched identification per model -> for each cluster, the candidate
classes (the network's choice and likely runners-up, from every model) placed
by point-to-plane ICP from several yaw starts, the best fit kept -> parameter
+ pose refinement inside the registry ranges (kept when it lowers the mean
deviation) -> rejection of poor fits (reported as unidentified, with the
reason), except where the furniture gate takes the cluster for furniture: an
approximate fit; where the gate's group contradicts a fit's (a stool fitted as a small
table), that group's classes are fitted instead -> per-point deviations for every input point of each
fitted cluster.

Frames: *scan* = the input points' own frame; *levelled* = ``R @ p + t``,
floor at z = 0, z up. Matrices reported map template space to the scan frame.

The stages live in the modules beside this one: segmentation (floor, planes, clusters),
identification and footprint (the networks), rounds (placing, refining, judging one
cluster list), verdicts (what is kept). This module runs them in order and assembles
the result.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..errors import ScanToCADError
from ..fitting import Evaluate, check_mesh
from ..gate import GROUPS, cluster_features, group_probabilities, load_gate
from ..registry import Registry, load_registry
from .clusters import furniture_pieces, split_cluster, split_pieces
from .common import Cancel, Progress, _group_indices, _Stages
from .footprint import Frame, base_size, footprint_matches
from .identification import _model_items, is_frame_bound
from .results import Cluster, FittedObject, ReconstructResult
from .rounds import Round
from .segmentation import Segmentation, _segment
from .settings import ReconstructSettings, fixed_indices
from .verdicts import drop_doubtful, drop_duplicates, keep_approximate, size_verdict, unit_hint, why_empty


def reconstruct(points: np.ndarray, models, evaluate: Evaluate,
                settings: ReconstructSettings | None = None,
                progress: Progress | None = None, cancel: Cancel | None = None,
                registry: Registry | None = None) -> ReconstructResult:
    """Reconstruct a scanned scene into fitted parametric templates.

    points: (N, 3) scan points in any frame (never modified; NaN rows ignored).
    models: a Model, a list of them or {name: Model}; each has
        ``predict(list of (n, 3) levelled clouds, variants=n) -> list of Prediction``
        (and, for the models named in settings.subset_models, a ``subsets=True`` keyword)
        (class_name, confidence, params (k,) raw units).
    evaluate: ``evaluate(class_name, params (k,)) -> (V (n, 3), F (m, 3))`` in template space.
    Raises ScanToCADError for unusable input (too few points, bad settings) and
    Cancelled when `cancel()` returns True. A scene where nothing is found gives
    an empty result with a message.
    """
    # The fitting does many tiny linear-algebra calls (least-squares SVDs of ~2000 x 12
    # Jacobians); a multi-threaded BLAS spends far longer synchronising its threads on
    # those than computing (150 ms instead of 0.3 ms per SVD on a busy 2-core machine).
    with _single_thread_blas():
        return _reconstruct(points, models, evaluate, settings, progress, cancel, registry)


def _single_thread_blas():
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: only speed depends on it
        import contextlib
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def _reconstruct(points, models, evaluate, settings, progress, cancel, registry) -> ReconstructResult:
    settings = settings or ReconstructSettings()
    settings.validate()
    registry = registry or load_registry()
    for knob_name in ("refine_fixed", "refine_search"):  # an unknown parameter name fails before any work
        for name in getattr(settings, knob_name):
            if name in registry.names:
                fixed_indices(registry.get(name), settings, knob_name)
    st = _Stages(progress, cancel)
    messages: list[str] = []
    seg = _segment(points, settings, st, messages)
    hint = unit_hint(np.ptp(seg.lev[seg.keep], axis=0) if seg.keep.any() else np.zeros(0))
    if hint:
        messages.append(hint)
    if not seg.built:
        messages.append("No object-sized clusters were found in the scan")
        st.total()
        return ReconstructResult([], [], st.timings, seg.R, seg.t, seg.floor_height, seg.floor_found,
                                 seg.n_input, settings, messages, seg.dropped)

    run = Reconstruction(seg, models, evaluate, registry, st)
    objects, unidentified = run.identify_and_fit(seg.built, 0.4, 0.9)
    objects, unidentified = run.split_furniture(objects, unidentified)
    objects, unidentified = run.split_poor_fits(objects, unidentified)
    objects, unidentified = run.retry_every_class(objects, unidentified)
    objects, unidentified = run.regroup(objects, unidentified)
    # The verdicts over all fitted objects, then the result.
    objects, unidentified = drop_duplicates(objects, unidentified, run.fit_info, settings)
    objects, unidentified = drop_doubtful(objects, unidentified, run.fit_info, settings)
    objects, unidentified = keep_approximate(objects, unidentified, run.fit_info, run.furniture_gate(messages),
                                             settings)
    if not objects:
        messages.append(why_empty(unidentified, seg.dropped, settings))
    st.report(1.0, f"Done: {len(objects)} objects, {len(unidentified)} unidentified")
    st.total()
    return ReconstructResult(objects, unidentified, st.timings, seg.R, seg.t, seg.floor_height,
                             seg.floor_found, seg.n_input, settings, messages, seg.dropped)


class Reconstruction:
    """The second half of one reconstruction, after segmentation: what its rounds share
    (the random draws, the frame-bound models' bases, the predictions and the fitted
    objects' meshes) and the retries that run rounds again."""

    def __init__(self, seg: Segmentation, models, evaluate: Evaluate, registry: Registry, st: _Stages):
        settings = seg.settings
        self.seg, self.models, self.evaluate, self.registry, self.st = seg, models, evaluate, registry, st
        self.settings = settings
        self.rng = np.random.default_rng(settings.seed)
        self.L_inv = np.eye(4)  # levelled -> scan frame
        self.L_inv[:3, :3], self.L_inv[:3, 3] = seg.R.T, -seg.R.T @ seg.t
        self.bases = self._frame_bound_bases()
        self.fit_info: dict = {}  # id(fitted object): (cluster, V, F, pose, some of its levelled points)
        self.every_class = replace(settings, candidate_probability=0.0, max_class_candidates=1 << 30)
        self.predictions_of: dict = {}  # id(cluster): its predictions [(prediction, model name, frame hint)]
        self.entries = {id(c): (vidx, local) for c, vidx, local in seg.built}  # every cluster made
        self.gate_views: dict = {}  # id(cluster): its gate_view, asked by regroup and keep_approximate

    def make_cluster(self, vidx: np.ndarray, local: np.ndarray | None = None):
        """seg.make_cluster, the new cluster entered in `entries` (the retries, the gate find its points)."""
        built = self.seg.make_cluster(vidx, local)
        self.entries[id(built[0])] = built[1:]
        self.gate_views.pop(id(built[0]), None)  # an id of a cluster gone may come back
        return built

    def furniture_gate(self, messages: list) -> "Reconstruction | None":
        """self as the gate keep_approximate asks (judge), where a model has a furniture gate
        beside it (addon/gate.py); None, with a message when it matters, where none has."""
        for name, model in _model_items(self.models, self.settings.model):
            gate = load_gate(model.path) if isinstance(getattr(model, "path", None), str) else None
            if gate is not None:
                self._gate = (name, model, gate)
                return self
        if any(c.approximate is not None for c, _, _ in self.seg.built):
            messages.append("No furniture gate beside the model: approximate fits are not kept")
        return None

    def judge(self, c: Cluster) -> tuple[float, str]:
        """(P(furniture), its group: the gate's P(chairs) where the gate has one, else the
        network's group vote) of a cluster, from the gate's model."""
        p, _, vote = self.gate_view(c)
        return p, vote

    def gate_view(self, c: Cluster) -> tuple[float, float | None, str]:
        """(P(furniture), the gate's P(chairs) or None without group trees, the group vote)
        of a cluster, from the gate's model (furniture_gate must have found one)."""
        if id(c) not in self.gate_views:
            self.gate_views[id(c)] = self._gate_view(c)
        return self.gate_views[id(c)]

    def _gate_view(self, c: Cluster) -> tuple[float, float | None, str]:
        name, model, gate = self._gate
        local = self.entries[id(c)][1]
        lev = self.seg.pts[local] @ self.seg.R.T + self.seg.t
        preds = [p for p, m, _ in self.predictions_of.get(id(c), []) if m == name]
        probs = preds[0].probabilities if preds else np.zeros(len(model.classes))
        groups = [tc.group for tc in model.classes]
        try:
            X, gp = cluster_features(lev, probs, groups, c.touches_floor, self.settings.seed)
        except ScanToCADError:  # too few points left to measure: not taken for furniture
            return 0.0, None, GROUPS[int(np.argmax(group_probabilities(probs, groups)[:len(GROUPS)]))]
        chairs = gate.chair_probability(X)  # the gate's own group where it has one, else the network's
        vote = GROUPS[int(np.argmax(gp[:len(GROUPS)]))] if chairs is None else GROUPS[int(chairs[0] < 0.5)]
        return float(gate.probability(X)[0]), None if chairs is None else float(chairs[0]), vote

    def _frame_bound_bases(self) -> dict[str, list[np.ndarray]]:
        """The bases of the frame-bound models' templates (the robot's does not depend on its
        angles): a frame whose footprint is unlike all of them is not worth an inference."""
        bases: dict[str, list[np.ndarray]] = {}
        for name, model in _model_items(self.models, self.settings.model):
            if is_frame_bound(model):
                bases[name] = [base_size(check_mesh(*self.evaluate(tc.name, tc.defaults), tc.name)[0],
                                         self.settings.footprint_band)
                               for tc in getattr(model, "classes", []) if tc.name in self.registry.by_name]
        return bases

    def frame_ok(self, name: str, frame: Frame) -> bool:
        """Could the frame's footprint be the base of one of model `name`'s templates?"""
        if not self.bases.get(name):
            return True
        return any(footprint_matches(frame, None, self.settings.footprint_band,
                                     self.settings.footprint_size_tolerance, base=b) for b in self.bases[name])

    def identify_and_fit(self, built: list, f0: float, f1: float, every: bool = False,
                         prior: dict | None = None, known: list | None = None, group: str | None = None
                         ) -> tuple[list[FittedObject], list[Cluster]]:
        """One Round over clusters `built`: (objects, unidentified)."""
        return Round(self, built, f0, f1, every, prior, known, group).run_round()

    def split_furniture(self, objects: list, unidentified: list) -> tuple[list, list]:
        """A poor fit of a cluster wider than split_furniture_extent may be touching pieces
        (chairs pushed against a table or each other): it is cut at its table tops and chair
        seats (clusters.furniture_pieces) and the pieces identified and fitted. A piece's fit
        counts where the furniture gate (if any) takes the piece for furniture of the fit's
        group (a box on a box, cut out of clutter, fits a pedestal table); the pieces replace
        the cluster only where their fits (close or approximate) hold more of its points within
        reject_distance than its own approximate fit. Pieces the gate refuses stay unidentified
        ("not furniture")."""
        s, lev = self.settings, self.seg.lev
        retry = [c for c in unidentified if c.reason == "poor fit" and c.size[:2].max() >= s.split_furniture_extent]
        pieces, owner = [], []
        for c in retry:
            vidx = self.entries[id(c)][0]
            groups = _group_indices(furniture_pieces(lev[vidx], s))
            if len(groups) < 2:
                continue
            for members in groups.values():
                if size_verdict(lev[vidx[members]], s) is None:
                    pieces.append(self.make_cluster(vidx[members]))
                    owner.append(id(c))
        if not pieces:
            return objects, unidentified
        self.st.report(0.9, f"Cutting {len(set(owner))} cluster(s) into tops and seats")
        objs2, unid2 = self.identify_and_fit(pieces, 0.9, 0.9)  # split_poor_fits goes on from 0.9
        by_points = {id(o.point_indices): o for o in objs2}
        gate = self.furniture_gate([])
        explained: dict[int, float] = {}  # owner: points within reject_distance of its pieces' fits
        refused: set[int] = set()  # pieces whose fit the gate does not take for furniture
        for (pc, _, _), ow in zip(pieces, owner):
            fit = by_points.get(id(pc.point_indices)) or pc.approximate
            if fit is not None and gate is not None:
                p, group = self.judge(pc)
                pc.furniture_probability = fit.furniture_probability = p
                if p < s.furniture_threshold or group != fit.group:
                    refused.add(id(pc))
                    fit = None
            explained[ow] = explained.get(ow, 0.0) + (fit.fit_share * pc.n_points if fit is not None else 0.0)
        solved = {id(c) for c in retry if explained.get(id(c), 0.0) >
                  (c.fit_share * c.n_points if c.approximate is not None else 0.0)}
        mine = [pc for (pc, _, _), ow in zip(pieces, owner) if ow in solved]
        for pc in mine:
            if id(pc) in refused:
                pc.reason, pc.approximate = "not furniture", None
        kept = {id(pc.point_indices) for pc in mine if id(pc) not in refused and id(pc.point_indices) in by_points}
        return objects + [o for o in objs2 if id(o.point_indices) in kept], \
            [c for c in unidentified if id(c) not in solved] + [pc for pc in mine if id(pc.point_indices) not in kept]

    def split_poor_fits(self, objects: list, unidentified: list) -> tuple[list, list]:
        """A poor fit of a large cluster is often two pieces of furniture joined (a chair
        pushed up to a table, a bridge of flying pixels): its voxels are clustered again,
        tighter, and the pieces identified and fitted; where a piece fits, the pieces
        replace the cluster. First the pieces after the fragment rules (split_pieces: a
        swivel chair's base and seat stay one); for a cluster none of whose pieces fits,
        the bare pieces (split_cluster: the fragment rules had joined what stood under a
        table to the table)."""
        s, st, lev = self.settings, self.st, self.seg.lev
        retry = [c for c in unidentified if c.reason == "poor fit" and c.size[:2].max() >= s.split_poor_fit_extent]
        bare: dict[int, np.ndarray] = {}  # split_cluster labels per cluster, for both rounds
        for k in range(2):
            if not retry:
                break
            f0 = 0.9 + 0.045 * k
            st.report(f0, f"Splitting {len(retry)} poorly fitting cluster(s)")
            pieces, owner = [], []
            for c in retry:
                vidx = self.entries[id(c)][0]
                if id(c) not in bare:
                    bare[id(c)] = split_cluster(lev[vidx], s)
                labels = split_pieces(lev[vidx], s, bare[id(c)]) if k == 0 else bare[id(c)]
                for members in _group_indices(labels).values():
                    if len(members) == len(vidx):
                        continue  # the cluster again, whole
                    piece = vidx[members]
                    if size_verdict(lev[piece], s) is None:
                        pieces.append(self.make_cluster(piece))
                        owner.append(id(c))
            st.done("cluster")
            if not pieces:
                continue
            objs2, unid2 = self.identify_and_fit(pieces, f0, f0 + 0.045)
            fitted = {id(o.point_indices) for o in objs2}
            solved = {ow for (pc, _, _), ow in zip(pieces, owner) if id(pc.point_indices) in fitted}
            left = {id(u) for u in unid2}
            objects = objects + objs2
            unidentified = [c for c in unidentified if id(c) not in solved] + \
                [pc for (pc, _, _), ow in zip(pieces, owner) if ow in solved and id(pc) in left]
            retry = [c for c in retry if id(c) not in solved]
        return objects, unidentified

    def retry_every_class(self, objects: list, unidentified: list) -> tuple[list, list]:
        """A standing cluster that no likely class fits may be one the network misnamed with
        confidence (a swivel chair called a pedestal table): every class is tried on it.
        Where one fits, it replaces the unidentified cluster."""
        again = [c for c in unidentified if c.reason == "poor fit" and c.touches_floor] \
            if self.settings.poor_fit_every_class else []
        if not again:
            return objects, unidentified
        fresh = [self.make_cluster(*self.entries[id(c)]) for c in again]
        prior: dict[int, dict[str, float]] = {}  # the best score of each class placed on it
        for c, (pc, _, _) in zip(again, fresh):
            scores = prior.setdefault(id(pc), {})
            for name, _, score in c.tried:
                scores[name] = min(score, scores.get(name, math.inf))
        # The same clusters as before: their predictions are reused (the networks would
        # see the same points again), and the classes placed on them are not placed again.
        known = [self.predictions_of.get(id(c)) for c in again]
        objs2, _ = self.identify_and_fit(fresh, 0.985, 0.99, every=True, prior=prior,
                                         known=None if any(k is None for k in known) else known)
        fitted = {id(o.point_indices) for o in objs2}
        solved = {id(c) for c, (pc, _, _) in zip(again, fresh) if id(pc.point_indices) in fitted}
        return objects + objs2, [c for c in unidentified if id(c) not in solved]

    def regroup(self, objects: list, unidentified: list) -> tuple[list, list]:
        """Where the furniture gate names the other group than the fit, the cluster is fitted
        again with the classes of the gate's group only (every class of it, the predictions
        reused), where the gate takes it for furniture: a table fit whose gate P(chairs) is at
        least regroup_chair_probability (a stool fits a small table's top), a chair fit whose
        gate P(tables) is at least regroup_table_probability (a pedestal side table fits a
        swivel chair's base; strict: a sofa's pieces must not become tables). Close fits, and
        where regroup_poor_fits the poor fits kept aside as approximate. The new fit replaces
        the old one, close where it meets the close-fit rules, else as the cluster's
        approximate fit (keep_approximate judges it); where no class of the group fits at
        all, the old fit stays."""
        s = self.settings
        to = {"tables": ("chairs", s.regroup_chair_probability), "chairs": ("tables", s.regroup_table_probability)}
        if all(t > 1.0 for _, t in to.values()) or self.furniture_gate([]) is None:
            return objects, unidentified
        def other_group(c, fit) -> str | None:
            """The group the gate names against the fit's, where it is sure enough."""
            group, threshold = to.get(fit.group, (None, math.inf))
            if threshold > 1.0 or not self.predictions_of.get(id(c)):
                return None
            p, chairs, _ = self.gate_view(c)
            sure = chairs is not None and (chairs if group == "chairs" else 1.0 - chairs) >= threshold
            return group if sure and p >= s.furniture_threshold else None

        todo = []  # (cluster, the close object it may replace or None, the gate's group)
        for o in objects:
            c = self.fit_info[id(o)][0]
            todo.append((c, o, other_group(c, o)))
        for c in unidentified if s.regroup_poor_fits else []:
            if c.approximate is not None and c.reason == "poor fit":
                todo.append((c, None, other_group(c, c.approximate)))
        todo = [t for t in todo if t[2] is not None]
        drop = set()  # the objects and clusters that a new fit replaces
        for group in GROUPS:
            mine = [(c, o) for c, o, g in todo if g == group]
            if not mine:
                continue
            fresh = [self.make_cluster(*self.entries[id(c)]) for c, _ in mine]
            objs2, unid2 = self.identify_and_fit(fresh, 0.99, 0.995, every=True, group=group,
                                                 known=[self.predictions_of[id(c)] for c, _ in mine])
            close = {id(o.point_indices): o for o in objs2}
            approx = {id(u.point_indices): u for u in unid2 if u.approximate is not None}
            for (c, old), (pc, _, _) in zip(mine, fresh):
                key = id(pc.point_indices)
                if key not in close and key not in approx:
                    continue  # no class of the group fits it at all: the old fit stays
                drop.add(id(old) if old is not None else id(c))
                if key in close:
                    objects = objects + [close[key]]
                else:
                    unidentified = unidentified + [approx[key]]
        return [o for o in objects if id(o) not in drop], [c for c in unidentified if id(c) not in drop]
