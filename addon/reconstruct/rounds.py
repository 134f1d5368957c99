"""One round of identification and fitting over a list of clusters: the networks name
each cluster, the candidate classes are placed by ICP, the best placement is refined and
judged. The pipeline runs a round on the scan's clusters, then on the pieces of poorly
fitting ones, then with every class on those still poorly fitted."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..fitting import (MeshDistance, Placement, check_mesh, coarse_placement, fit_quality, place_at_yaw,
                       pose_matrix, refine_fit, to_template)
from ..preprocess import SUBSET_POINTS
from .footprint import Frame, _footprint_clouds, footprint_matches
from .identification import _model_items, _n_classes, cascade_models, class_candidates, identify_all, is_frame_bound
from .results import Cluster, FittedObject
from .segmentation import network_clouds
from .settings import fixed_indices
from .verdicts import covers_template, size_compatible

if TYPE_CHECKING:
    from .pipeline import Reconstruction


@dataclass
class Candidate:
    """A class to try on a cluster: one model's guess, with its estimated parameters (raw
    units) and, from a frame-bound model, the frame the cluster was seen in."""
    name: str
    probability: float
    params: np.ndarray
    model: str
    hint: Frame | None


@dataclass
class Trial:
    """A candidate ready to place: its template, the parameters clipped to the registry's
    ranges, the mesh at them, and the margin by which its fit must beat the network's
    class to win."""
    candidate: Candidate
    template: Any  # registry.TemplateClass
    params: np.ndarray
    V: np.ndarray
    F: np.ndarray
    margin: float


@dataclass
class BestFit:
    """The best placement of a cluster so far: its rank (ICP score / (1 - margin), lower is
    better), the placement and the trial it placed."""
    rank: float
    placement: Placement
    trial: Trial


@dataclass
class Pending:
    """A cluster between the first placements and its fit: why it stays unidentified ("" if
    it does not), its candidates, the best fit so far, the rank a new class must beat, and
    the (class, model) whose margins the placements used (None: nothing placed yet)."""
    reason: str
    candidates: list[Candidate]
    best: BestFit | None = None
    floor: float = math.inf
    placed: tuple | None = None


class Round:
    """Identify and fit the clusters `built` [(Cluster, voxel indices, rows of pts)].

    The models that are not frame-bound (furniture) run on every cluster first and their
    candidates are placed; a frame-bound model (the robot) runs afterwards only on the
    clusters none of whose placed candidates scored within cascade_score. every: every
    class of each model is tried on every cluster (as on a floating one); prior:
    {id(cluster): {class: ICP score}} of classes placed on it before, not placed again (a
    new class must rank ahead of them to win); known: per cluster, its predictions from
    an earlier round on the same points (no network runs); group: only the classes of
    that registry group are tried (the furniture gate named it). f0, f1: the progress span."""

    def __init__(self, run: Reconstruction, built: list, f0: float, f1: float, every: bool = False,
                 prior: dict | None = None, known: list | None = None, group: str | None = None):
        self.run, self.built, self.f0, self.f1 = run, built, f0, f1
        self.every, self.prior, self.known, self.group = every, prior or {}, known, group
        self.settings, self.st, self.registry = run.settings, run.st, run.registry
        self.clouds: list = []
        self.big: list = []  # the clusters with more points, for subset_models (made when one runs)
        self.first: list = []
        self.later: list = []

    def run_round(self) -> tuple[list[FittedObject], list[Cluster]]:
        """(objects, unidentified) of the round's clusters."""
        st, built = self.st, self.built
        st.report(self.f0, f"Identifying {len(built)} clusters")
        if self.known is None:
            self.clouds, _ = network_clouds(self.run.seg, built, self.run.rng)
            self.first, self.later = cascade_models(_model_items(self.run.models, self.settings.model), self.settings)
        preds = self.identify(list(range(len(built))), self.first) if self.known is None else list(self.known)
        st.done("identify")
        mid = self.f0 + 0.2 * (self.f1 - self.f0)  # progress: identify and place up to here, then fit
        pending, needy = self.place_first(preds, mid)
        st.done("place")
        preds_later = dict(zip(needy, self.identify(needy, self.later)))
        if needy:
            st.done("identify")
        unidentified: list[Cluster] = []
        todo = []
        for i, (c, vidx, local) in enumerate(built):
            self.run.predictions_of[id(c)] = preds[i] + preds_later.get(i, [])
            if i in preds_later:
                pending[i].reason, pending[i].candidates = self.judge(c, self.run.predictions_of[id(c)])
            if pending[i].reason:
                c.reason, c.tried = pending[i].reason, []
                unidentified.append(c)
            else:
                todo.append((i, c, vidx, local))
        objects: list[FittedObject] = []
        for k, (i, c, vidx, local) in enumerate(todo):
            st.report(mid + (self.f1 - mid) * k / len(todo), f"Fitting {c.best_class} ({k + 1}/{len(todo)})")
            obj = self.fit(c, vidx, local, pending[i])
            if obj is None:
                unidentified.append(c)
            else:
                objects.append(obj)
        return objects, unidentified

    def identify(self, idx: list[int], items) -> list[list]:
        """The predictions [(prediction, model name, frame hint)] of models `items` for the
        clusters built[i], i in idx."""
        if not idx or not items:
            return [[] for _ in idx]
        s, seg = self.settings, self.run.seg
        footprints = None
        if any(is_frame_bound(m) for _, m in items):
            footprints = _footprint_clouds(seg.lev, seg.keep, seg.band, seg.floor_sigma,
                                           [self.built[i][1] for i in idx], s)
        cap = s.test_time_variants * SUBSET_POINTS
        if not self.big and cap > s.max_points_per_cluster and any(n in s.subset_models for n, _ in items):
            # Their own draw, so the other models' clouds and rng stay as they were.
            self.big[:] = network_clouds(seg, self.built, np.random.default_rng([s.seed, 1]), cap)[0]
        return identify_all([self.clouds[i] for i in idx], dict(items), "auto", s.footprint_band,
                            footprints, self.run.frame_ok, s.test_time_variants, cancel=self.st.cancel_cb,
                            bases=self.run.bases, fit_tolerance=s.footprint_fit_tolerance,
                            subset_clouds=[self.big[i] for i in idx] if self.big else None,
                            subset_models=s.subset_models)

    def place_first(self, preds: list, mid: float) -> tuple[list[Pending], list[int]]:
        """Judge every cluster on the first models' predictions and, where a frame-bound
        model may follow, place its candidates now: (per cluster its Pending, the clusters
        the frame-bound models are to see)."""
        s, st, built, later = self.settings, self.st, self.built, self.later
        later_classes = {tc.name for _, m in later for tc in getattr(m, "classes", [])}
        pending: list[Pending] = []
        needy: list[int] = []
        for i, ((c, vidx, local), per_model) in enumerate(zip(built, preds)):
            p = Pending(*self.judge(c, per_model))
            if not p.reason and later:
                st.report(self.f0 + (mid - self.f0) * i / len(built), f"Placing {c.best_class} ({i + 1}/{len(built)})")
                p.best, p.floor = self.place(c, self.run.seg.lev[vidx], p.candidates, None, math.inf)
                p.placed = (c.best_class, c.model)
            pending.append(p)
            scores = [sc for _, _, sc in c.tried] + [sc for n, sc in self.prior.get(id(c), {}).items()
                                                     if n not in later_classes]
            if later and (p.reason or not scores or min(scores) > s.cascade_score):
                needy.append(i)
        return pending, needy

    def judge(self, c: Cluster, per_model: list) -> tuple[str, list[Candidate]]:
        """Names the cluster's best guess from the predictions so far; (the reason it stays
        unidentified or "", the candidates to place)."""
        s, registry = self.settings, self.registry
        # A one-class model (the robot) is always certain; a multi-class model's own
        # confidence names the cluster's best guess.
        pred, model_name, _ = max(per_model, key=lambda pm: (_n_classes(pm[0]) > 1, float(pm[0].confidence)))
        c.best_class, c.best_confidence, c.model = str(pred.class_name), float(pred.confidence), model_name
        per_model_cands = [class_candidates(pr, s, registry) for pr, _, _ in per_model]
        try_cands = [class_candidates(pr, self.run.every_class, registry) for pr, _, _ in per_model] \
            if self.every or not c.touches_floor else per_model_cands
        cands = [Candidate(n, p, v, m, hint) for (_, m, hint), cc in zip(per_model, try_cands) for n, p, v in cc]
        if self.group is not None:
            cands = [cd for cd in cands if cd.name in registry.by_name and registry.get(cd.name).group == self.group]
            if not cands:
                return f"no class of the group {self.group}", cands
        if c.best_class not in registry.by_name:
            return "unknown class", cands
        if max(sum(p for _, p, _ in cc) for cc in per_model_cands) < s.confidence_threshold:
            return "low confidence", cands
        if s.require_floor_contact and not c.touches_floor:
            return "does not touch the floor", cands
        return "", cands

    def place(self, c: Cluster, proc: np.ndarray, cands: list[Candidate], best: BestFit | None,
              floor: float) -> tuple[BestFit | None, float]:
        """Places each candidate class (the network's choice and runners-up it finds likely,
        with their own estimated parameters) on the cluster's levelled voxels `proc` by ICP:
        (best, floor), the best fit so far and the rank a new class must beat (classes
        placed on it before). In the every-class retry each class's yaw starts are run
        coarsely first and only the every_class_polish classes ranked best are finished;
        the others are recorded on the cluster with their coarse score."""
        s = self.settings
        any_class = self.every or not c.touches_floor  # every class tried: the network's word is missing
        screen = self.every and s.every_class_polish > 0
        before = self.prior.get(id(c), {})
        ranked = []  # screened: (coarse rank, order, CoarsePlacement, Trial)
        for cand in cands:  # the candidates of every model
            if cand.name not in self.registry.by_name:
                continue
            # Another class than the network's choice must fit clearly better to win:
            # similar templates (a sled chair without its runners and a four-legged
            # one) fit within a few per cent of each other.
            margin = 0.0 if cand.name == c.best_class else \
                s.class_switch_margin if cand.model == c.model else s.model_switch_margin
            if cand.name in before:
                floor = min(floor, before[cand.name] / (1.0 - margin))
                continue
            trial = self._trial(c, cand, margin, any_class)
            if trial is None:
                continue
            if cand.hint is None:
                coarse = coarse_placement(proc, trial.V, trial.F, trial.template.yaw_symmetry, s.icp_yaw_starts,
                                          inlier_distance=s.icp_inlier_distance, seed=s.seed, cancel=self.st.check)
                if screen:  # finished below if it ranks among the best
                    ranked.append((coarse.score / (1.0 - margin), len(ranked), coarse, trial))
                    continue
                placement = coarse.polish()
            else:  # a frame-bound candidate stands in its measured frame: only x, y are solved
                self.st.check()
                placement = place_at_yaw(proc, trial.V, trial.F, cand.hint.yaw, (cand.hint.x, cand.hint.y),
                                         inlier_distance=s.icp_inlier_distance, seed=s.seed)
            best = self._consider(c, best, placement, trial)
        chosen = {order for _, order, _, _ in sorted(ranked, key=lambda r: r[:2])[:s.every_class_polish]}
        for _, order, coarse, trial in ranked:  # in candidate order
            if order in chosen:
                best = self._consider(c, best, coarse.polish(), trial)
            else:
                c.tried.append((trial.candidate.name, trial.candidate.probability, coarse.score))
        return best, floor

    def _trial(self, c: Cluster, cand: Candidate, margin: float, any_class: bool) -> Trial | None:
        """The candidate's template at its estimate, or None where the cluster cannot be it."""
        s = self.settings
        tc = self.registry.get(cand.name)
        params = tc.clip(np.asarray(cand.params, dtype=np.float64))
        V, F = check_mesh(*self.run.evaluate(tc.name, params), tc.name)
        if cand.hint is not None and not footprint_matches(cand.hint, V, s.footprint_band,
                                                           s.footprint_size_tolerance):
            return None  # what it stands on is not the template's base (a sliver, a box)
        if any_class and not size_compatible(c.size, V, s, c.touches_floor):
            return None  # covers_template would refuse it, or it cannot hold the cluster
        return Trial(cand, tc, params, V, F, margin)

    @staticmethod
    def _consider(c: Cluster, best: BestFit | None, placement: Placement, trial: Trial) -> BestFit | None:
        """Records a placement on the cluster; the better of it and `best`."""
        c.tried.append((trial.candidate.name, trial.candidate.probability, placement.score))
        rank = placement.score / (1.0 - trial.margin)
        if best is None or rank < best.rank:
            best = BestFit(rank, placement, trial)
        return best

    def fit(self, c: Cluster, vidx: np.ndarray, local: np.ndarray, p: Pending) -> FittedObject | None:
        """The cluster's remaining candidates placed, the best refined and judged: the
        fitted object, or None with c.reason set."""
        st = self.st
        any_class = self.every or not c.touches_floor  # every class tried: the network's word is missing
        proc = self.run.seg.lev[vidx]
        if p.placed == (c.best_class, c.model):  # the first round's placements stand: add the rest
            later_names = {n for n, _ in self.later}
            best, floor = self.place(c, proc, [cand for cand in p.candidates if cand.model in later_names],
                                     p.best, p.floor)
        else:  # placed with other margins, or not at all
            c.tried = []
            best, floor = self.place(c, proc, p.candidates, None, math.inf)
        if best is None or best.rank >= floor:
            c.reason = "footprint unlike the template's" if best is None and not self.prior.get(id(c)) \
                else "poor fit"
            st.done("place")
            return None
        st.done("place")
        obj = self._refine_and_judge(c, local, best, any_class)
        st.done("deviations")
        return obj

    def _refine_and_judge(self, c: Cluster, local: np.ndarray, best: BestFit, any_class: bool
                          ) -> FittedObject | None:
        """Refines the best placement (kept when it lowers the mean deviation), measures every
        point of the cluster against it and rejects poor fits and templates the cluster is
        too small for: the fitted object, or None with c.reason set."""
        s, seg, run = self.settings, self.run.seg, self.run
        trial, place = best.trial, best.placement
        tc, params0, V, F = trial.template, trial.params, trial.V, trial.F
        hint = trial.candidate.hint
        p_lev = seg.pts[local] @ seg.R.T + seg.t
        # Before/after comparisons on a fixed random subset (the mean of 20k distances is
        # within a fraction of a percent of the full cluster's); the per-point
        # deviations of the final fit are computed for every point below.
        sub = p_lev if len(p_lev) <= s.compare_points else \
            p_lev[run.rng.choice(len(p_lev), s.compare_points, replace=False)]
        d_sub = MeshDistance(V, F)(to_template(sub, place.pose))
        d_before = float(d_sub.mean())
        params, pose, V_fit, F_fit, refined = params0, place.pose, V, F, False
        hopeless = float(np.mean(d_sub < s.reject_distance)) < s.min_fitness_to_refine
        if s.refine and not hopeless:
            ref = refine_fit(sub, tc.name, tc.lows, tc.highs, run.evaluate, params0, place.pose,
                             max_evaluations=int(s.refine_evaluations_by_group.get(tc.group, s.refine_evaluations)),
                             n_points=s.refine_points, seed=s.seed, cancel=self.st.check,
                             fixed=fixed_indices(tc, s),
                             yaw_tolerance=None if hint is None else math.radians(s.frame_yaw_tolerance_deg),
                             mean_before=d_before, give_up=s.refine_give_up,
                             plateau=tuple(s.refine_plateau) or None, give_up_distance=s.reject_distance,
                             held_jacobian=s.refine_linearised,
                             search=fixed_indices(tc, s, "refine_search"), search_values=s.refine_search_values,
                             search_evaluations=s.refine_search_evaluations, search_starts=s.refine_search_starts,
                             search_margin=s.refine_search_margin)
            if ref.improved:  # its mean deviation over `sub` is below d_before
                params, pose, V_fit, F_fit, refined = ref.params, ref.pose, ref.V, ref.F, True
            self.st.done("refine")
        p_tpl = to_template(p_lev, pose)
        d_fit = MeshDistance(V_fit, F_fit)(p_tpl)
        rmse, fitness, _ = fit_quality(d_fit, s.icp_inlier_distance, 1.0)
        share = float(np.mean(d_fit < s.reject_distance)) if len(d_fit) else 0.0
        ext = V_fit.max(axis=0) - V_fit.min(axis=0)
        covers = covers_template(c.size, p_tpl, ext, s, None if c.touches_floor else float(V_fit[:, 2].max()))
        poor = share < s.min_fitness or fitness < s.min_inlier_fitness or \
            (any_class and fitness < s.every_class_min_fitness)
        M = run.L_inv @ pose_matrix(*pose)
        obj = FittedObject(
            class_name=tc.name, group=tc.group, confidence=trial.candidate.probability, network_class=c.best_class,
            classes_tried=list(c.tried),
            params=tc.as_dict(params), matrix=M, position=M[:3, 3].copy(),
            yaw_deg=math.degrees(pose[0]) % 360.0, rmse=rmse, fitness=fitness,
            mean_dev=float(d_fit.mean()), max_dev=float(d_fit.max()), std_dev=float(d_fit.std()),
            mean_dev_before_refine=float(d_before), refined=refined,
            n_points=c.n_points, point_indices=c.point_indices, deviations=d_fit.astype(np.float32),
            network_params=tc.as_dict(params0), model=trial.candidate.model or "", touches_floor=c.touches_floor,
            fit_share=share)
        if poor or not covers:
            # The best fit of the named template leaves much of the cluster far from it,
            # or the cluster is a small piece of the template's size: not that template
            # (clutter, a misidentification, or a piece no template matches closely);
            # report, do not place. A poor fit that still holds approximate_min_share is
            # kept aside: the furniture gate may yet take it as an approximate fit.
            c.reason = "poor fit" if poor else "smaller than the template"
            c.fit_share = share
            # Lower than the template (a stool under a chair's back) may still be approximate.
            low = not covers and c.touches_floor and s.approximate_min_height_ratio < s.min_extent_ratio and \
                covers_template(c.size, p_tpl, ext, s, None, s.approximate_min_height_ratio)
            if (covers or low) and share >= s.approximate_min_share:
                obj.fit, c.approximate = "approximate", obj
                run.fit_info[id(obj)] = (c, V_fit, F_fit, pose, sub[::max(1, len(sub) // 2000)])
            return None
        run.fit_info[id(obj)] = (c, V_fit, F_fit, pose, sub[::max(1, len(sub) // 2000)])
        return obj
