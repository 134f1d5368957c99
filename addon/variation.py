"""Furniture beyond the templates, and things that are not furniture, for training data only.

A room (addon.rooms.make_room) gets its meshes from an ``evaluate(class, params)``
callable; ``VariedEvaluate`` wraps one so that some instances come out as a template
with parts no template has (armrests, cushions, a headrest, castors; a drawer unit or
things on a table), and some as a non-furniture object of the same footprint class
(a bin, a plant, a person, a lamp, a monitor on a low unit, a door leaf, a bag). The
templates themselves never change. The choice is a pure function of (class, params,
seed), so a room is still byte-identical from its seed, and ``kind_of`` tells a caller
which instance became what.

Template frame (docs/DESIGN.md): metres, z up, standing on z = 0, footprint centred on
the origin, a chair's front towards -y.
"""
from __future__ import annotations

import hashlib
from typing import Callable

import numpy as np

Evaluate = Callable[[str, np.ndarray], tuple[np.ndarray, np.ndarray]]

#: What an instance can become: its template, a varied template, or not furniture.
KINDS = ("template", "varied", "other")
OTHER_SHAPES = ("bin", "plant", "person", "lamp", "monitor", "door", "bag", "column")


def _box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box from corner lo to corner hi (12 outward triangles)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    V = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32)
    return V, F


def _cylinder(radius: float, z0: float, z1: float, xy=(0.0, 0.0), n: int = 16,
              open_top: bool = False, radius_top: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A (possibly tapered) cylinder about a vertical axis through xy, capped (top optional)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rt = radius if radius_top is None else radius_top
    ring0 = np.c_[xy[0] + radius * np.cos(a), xy[1] + radius * np.sin(a), np.full(n, z0)]
    ring1 = np.c_[xy[0] + rt * np.cos(a), xy[1] + rt * np.sin(a), np.full(n, z1)]
    V = np.vstack([ring0, ring1, [[xy[0], xy[1], z0], [xy[0], xy[1], z1]]])
    i = np.arange(n)
    j = (i + 1) % n
    side = np.r_[np.c_[i, j, n + j], np.c_[i, n + j, n + i]]
    bottom = np.c_[np.full(n, 2 * n), j, i]
    F = [side, bottom] + ([] if open_top else [np.c_[np.full(n, 2 * n + 1), n + i, n + j]])
    return V, np.vstack(F).astype(np.int32)


def _blob(center, radius: float, rng: np.random.Generator, n: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """A lumpy sphere (foliage, a head): an icosphere-like UV sphere with radial noise."""
    u = np.linspace(0, np.pi, n)
    v = np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    r = radius * (1.0 + 0.18 * rng.standard_normal(uu.shape))
    r[0, :], r[-1, :] = radius, radius
    V = np.c_[(r * np.sin(uu) * np.cos(vv)).ravel(), (r * np.sin(uu) * np.sin(vv)).ravel(),
              (r * np.cos(uu)).ravel()] + np.asarray(center, float)
    F = []
    m = 2 * n
    for a in range(n - 1):
        for b in range(m):
            p, q = a * m + b, a * m + (b + 1) % m
            F += [[p, p + m, q + m], [p, q + m, q]]
    return V, np.asarray(F, np.int32)


def _merge(parts) -> tuple[np.ndarray, np.ndarray]:
    Vs, Fs, off = [], [], 0
    for V, F in parts:
        Vs.append(np.asarray(V, float))
        Fs.append(np.asarray(F, np.int64) + off)
        off += len(V)
    return np.vstack(Vs), np.vstack(Fs).astype(np.int32)


def seat_height(V: np.ndarray, F: np.ndarray, lo: float = 0.3, hi: float = 0.65) -> float | None:
    """Height of the largest horizontal surface between lo and hi (a chair's seat), by
    the area of near-horizontal triangles in 1 cm bins; None where there is none."""
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(n, axis=1)
    flat = np.abs(n[:, 2]) > 0.9 * np.maximum(np.linalg.norm(n, axis=1), 1e-12)
    z = tri[:, :, 2].mean(axis=1)
    ok = flat & (z >= lo) & (z <= hi)
    if not ok.any():
        return None
    bins = np.floor((z[ok] - lo) / 0.01).astype(int)
    w = np.bincount(bins, weights=area[ok])
    return float(z[ok][bins == int(np.argmax(w))].max())


def vary_chair(V, F, rng: np.random.Generator):
    """A chair template with some of: armrests, a seat cushion, a headrest, castors."""
    parts = [(V, F)]
    lo, hi = V.min(0), V.max(0)
    zs = seat_height(V, F) or 0.45
    near = V[np.abs(V[:, 2] - zs) < 0.03]
    slo, shi = (near.min(0), near.max(0)) if len(near) else (lo, hi)
    picks = rng.random(4) < np.array([0.55, 0.4, 0.25, 0.25])
    if not picks.any():
        picks[int(rng.integers(4))] = True
    if picks[0]:  # armrests: a bar each side with a front post, at 18-28 cm above the seat
        za = zs + rng.uniform(0.18, 0.28)
        w, t = rng.uniform(0.04, 0.09), rng.uniform(0.03, 0.06)
        y0, y1 = slo[1] + rng.uniform(0.0, 0.06), shi[1]
        for sx in (-1, 1):
            x = (shi[0] if sx > 0 else slo[0]) + sx * rng.uniform(0.0, 0.04)
            xa, xb = (x, x + sx * w)
            parts.append(_box([min(xa, xb), y0, za - t], [max(xa, xb), y1, za]))
            parts.append(_box([min(xa, xb), y0, zs], [max(xa, xb), y0 + 0.04, za - t]))
    if picks[1]:  # a cushion on the seat, 5-12 cm thick and a little wider
        th, grow = rng.uniform(0.05, 0.12), rng.uniform(0.0, 0.03)
        parts.append(_box([slo[0] - grow, slo[1] - grow, zs], [shi[0] + grow, shi[1] - 0.05, zs + th]))
    if picks[2]:  # a headrest above the back
        back = V[V[:, 1] > hi[1] - 0.1]
        top = back[:, 2].max() if len(back) else hi[2]
        hw = rng.uniform(0.12, 0.22)
        parts.append(_box([-hw, hi[1] - 0.08, top], [hw, hi[1], top + rng.uniform(0.12, 0.22)]))
    if picks[3]:  # castors under the lowest points
        feet = V[V[:, 2] < lo[2] + 0.02]
        for p in feet[rng.permutation(len(feet))[:5]]:
            parts.append(_box(p + [-0.03, -0.03, -0.05], p + [0.03, 0.03, 0.0]))
    Vv, Fv = _merge(parts)
    Vv[:, 2] -= min(Vv[:, 2].min(), 0.0)  # castors lift it: it still stands on z = 0
    return Vv, Fv


def vary_table(V, F, rng: np.random.Generator):
    """A table template with some of: a drawer unit under the top, things on the top."""
    parts = [(V, F)]
    lo, hi = V.min(0), V.max(0)
    top = hi[2]
    picks = rng.random(2) < np.array([0.4, 0.75])
    if not picks.any():
        picks[1] = True
    if picks[0]:  # a drawer unit hanging under one end of the top
        w = rng.uniform(0.3, 0.45) * min(1.0, (hi[0] - lo[0]) / 1.0)
        side = rng.choice([-1, 1])
        x0 = hi[0] - 0.08 - w if side > 0 else lo[0] + 0.08
        h = rng.uniform(0.15, 0.6) * top
        parts.append(_box([x0, lo[1] + 0.08, top - 0.03 - h], [x0 + w, hi[1] - 0.08, top - 0.03]))
    if picks[1]:  # books, a laptop, a monitor, a cup on the top
        for _ in range(int(rng.integers(1, 5))):
            kind = rng.choice(["book", "laptop", "monitor", "cup"])
            cx = rng.uniform(lo[0] + 0.15, hi[0] - 0.15) if hi[0] - lo[0] > 0.3 else 0.0
            cy = rng.uniform(lo[1] + 0.15, hi[1] - 0.15) if hi[1] - lo[1] > 0.3 else 0.0
            if kind == "book":
                s = rng.uniform([0.15, 0.2, 0.02], [0.25, 0.3, 0.08])
                parts.append(_box([cx - s[0] / 2, cy - s[1] / 2, top], [cx + s[0] / 2, cy + s[1] / 2, top + s[2]]))
            elif kind == "laptop":
                parts.append(_box([cx - 0.17, cy - 0.12, top], [cx + 0.17, cy + 0.12, top + 0.02]))
                parts.append(_box([cx - 0.17, cy + 0.1, top], [cx + 0.17, cy + 0.12, top + 0.22]))
            elif kind == "monitor":
                parts.append(_box([cx - 0.1, cy - 0.1, top], [cx + 0.1, cy + 0.1, top + 0.02]))
                parts.append(_box([cx - 0.02, cy - 0.02, top], [cx + 0.02, cy + 0.02, top + 0.15]))
                parts.append(_box([cx - 0.28, cy - 0.02, top + 0.12], [cx + 0.28, cy + 0.02, top + 0.45]))
            else:
                parts.append(_cylinder(0.04, top, top + 0.1, (cx, cy), n=10, open_top=True))
    return _merge(parts)


def upholstered_chair(rng: np.random.Generator, sofa: bool = False):
    """An armchair (or, sofa: a two- or three-seat sofa) of upholstered blocks, as no
    template is: a seat block on short legs or a plinth, thick arms, a thick back, and a
    cushion on the seat; front towards -y, standing on z = 0, centred on the origin."""
    w = rng.uniform(1.4, 2.2) if sofa else rng.uniform(0.65, 1.0)
    d, zs = rng.uniform(0.7, 0.95), rng.uniform(0.38, 0.48)
    back_top, arm_top = rng.uniform(0.72, 1.05), rng.uniform(0.52, 0.7)
    arm_w, back_d = rng.uniform(0.08, 0.25), rng.uniform(0.12, 0.3)
    foot = rng.uniform(0.0, 0.15)
    foot = foot if foot > 0.02 else 0.0  # on legs, or a plinth on the floor
    x0, x1, y0, y1 = -w / 2, w / 2, -d / 2, d / 2
    parts = [_box([x0 + arm_w, y0, foot], [x1 - arm_w, y1 - back_d, zs - 0.08]),       # seat block
             _box([x0 + arm_w, y0 + 0.02, zs - 0.08], [x1 - arm_w, y1 - back_d, zs]),  # cushion
             _box([x0, y1 - back_d, foot], [x1, y1, back_top])]                          # back
    for xa, xb in ((x0, x0 + arm_w), (x1 - arm_w, x1)):
        parts.append(_box([xa, y0 + rng.uniform(0.0, 0.08), foot], [xb, y1, arm_top]))
    if foot:
        for x in (x0 + 0.05, x1 - 0.05):
            for y in (y0 + 0.05, y1 - 0.05):
                parts.append(_cylinder(0.025, 0.0, foot, (x, y), n=8))
    V, F = _merge(parts)
    if rng.random() < 0.5:  # rounded: the top corners pulled in
        V = V.copy()
        top = V[:, 2] > zs
        V[top, :2] *= 1.0 - 0.12 * ((V[top, 2] - zs) / max(back_top - zs, 1e-3))[:, None]
    return V, F


def other_shape(shape: str, rng: np.random.Generator):
    """A non-furniture object standing on z = 0, centred on the origin."""
    if shape == "bin":
        r = rng.uniform(0.12, 0.25)
        return _cylinder(r, 0.0, rng.uniform(0.3, 0.7), n=20, open_top=True, radius_top=r * rng.uniform(1.0, 1.2))
    if shape == "plant":
        pot_h, r = rng.uniform(0.2, 0.45), rng.uniform(0.12, 0.25)
        parts = [_cylinder(r, 0.0, pot_h, n=16, radius_top=r * 1.15)]
        for _ in range(int(rng.integers(3, 8))):
            c = [rng.normal(0, 0.12), rng.normal(0, 0.12), pot_h + rng.uniform(0.15, 1.0)]
            parts.append(_blob(c, rng.uniform(0.1, 0.25), rng))
        return _merge(parts)
    if shape == "person":
        h = rng.uniform(1.5, 1.9)
        leg = 0.47 * h
        parts = [_cylinder(0.07, 0.0, leg, (-0.1, 0.0), n=10), _cylinder(0.07, 0.0, leg, (0.1, 0.0), n=10),
                 _box([-0.2, -0.12, leg], [0.2, 0.12, 0.82 * h]),
                 _cylinder(0.05, 0.5 * h, 0.8 * h, (-0.25, 0.0), n=8), _cylinder(0.05, 0.5 * h, 0.8 * h, (0.25, 0.0), n=8),
                 _blob([0.0, 0.0, 0.9 * h], 0.1, rng)]
        return _merge(parts)
    if shape == "lamp":
        h = rng.uniform(1.2, 1.8)
        return _merge([_cylinder(0.15, 0.0, 0.03, n=16), _cylinder(0.015, 0.03, h - 0.2, n=8),
                       _cylinder(0.2, h - 0.25, h, n=16, open_top=True, radius_top=0.12)])
    if shape == "monitor":  # a screen on a low unit (a TV bench)
        w, d, h = rng.uniform(0.8, 1.6), rng.uniform(0.3, 0.45), rng.uniform(0.35, 0.6)
        sw = rng.uniform(0.6, 1.2)
        return _merge([_box([-w / 2, -d / 2, 0.0], [w / 2, d / 2, h]),
                       _box([-sw / 2, -0.03, h + 0.08], [sw / 2, 0.03, h + 0.08 + sw * 0.58]),
                       _box([-0.05, -0.05, h], [0.05, 0.05, h + 0.1])])
    if shape == "door":  # a door leaf standing ajar
        return _box([-rng.uniform(0.35, 0.45), -0.02, 0.0], [rng.uniform(0.35, 0.45), 0.02, rng.uniform(1.9, 2.0)])
    if shape == "bag":
        s = rng.uniform([0.25, 0.12, 0.25], [0.5, 0.3, 0.6])
        return _merge([_box([-s[0] / 2, -s[1] / 2, 0.0], [s[0] / 2, s[1] / 2, s[2]]),
                       _blob([0.0, 0.0, s[2]], 0.5 * s[1], rng, n=6)])
    if shape == "column":  # a pillar or a pipe from floor to near the ceiling
        if rng.random() < 0.5:
            return _cylinder(rng.uniform(0.1, 0.3), 0.0, rng.uniform(1.6, 1.95), n=20)
        s = rng.uniform(0.2, 0.45)
        return _box([-s / 2, -s / 2, 0.0], [s / 2, s / 2, rng.uniform(1.6, 1.95)])
    raise ValueError(f"unknown shape {shape!r}")


class VariedEvaluate:
    """evaluate(class, params) -> (V, F) that gives, for a share of the calls, a varied
    template (p_varied) or a non-furniture object (p_other) in place of the template.

    The choice and the shape are drawn from a hash of (seed, class, params), so the same
    call gives the same mesh and a room stays byte-identical from its seed."""

    def __init__(self, evaluate: Evaluate, groups: dict[str, str], seed: int = 0,
                 p_varied: float = 0.35, p_other: float = 0.25):
        self.evaluate, self.groups, self.seed = evaluate, dict(groups), int(seed)
        self.p_varied, self.p_other = float(p_varied), float(p_other)

    def _rng(self, class_name: str, params) -> np.random.Generator:
        h = hashlib.sha256(f"{self.seed}|{class_name}|".encode()
                           + np.asarray(params, np.float64).tobytes()).digest()
        return np.random.default_rng(int.from_bytes(h[:8], "little"))

    def kind_of(self, class_name: str, params) -> str:
        """'template', 'varied' or 'other' for this call (what __call__ returns)."""
        if self.groups.get(class_name) not in ("chairs", "tables"):
            return "template"
        u = self._rng(class_name, params).random()
        return "other" if u < self.p_other else "varied" if u < self.p_other + self.p_varied else "template"

    def __call__(self, class_name: str, params) -> tuple[np.ndarray, np.ndarray]:
        kind = self.kind_of(class_name, params)
        rng = self._rng(class_name, params)
        rng.random()  # the draw kind_of made
        if kind == "other":
            return other_shape(str(rng.choice(OTHER_SHAPES)), rng)
        V, F = self.evaluate(class_name, params)
        if kind == "template":
            return V, F
        V, F = np.asarray(V, float), np.asarray(F)
        return vary_chair(V, F, rng) if self.groups[class_name] == "chairs" else vary_table(V, F, rng)


# ------------------------------------------------- training-set variation (generate --variation)
#: What vary_piece can add or change (a sample's `variation` lists those it applied).
CHAIR_CHANGES = ("arms_cushion_headrest_castors", "upholstery", "swivel_base", "thickness",
                 "extra_rail", "missing_rail", "bag", "clothes")
TABLE_CHANGES = ("drawers_things", "pedestal", "thickness", "extra_rail", "missing_rail")


def parts_of(V: np.ndarray, F: np.ndarray) -> list[np.ndarray]:
    """The mesh's connected parts (faces joined by shared vertices) -> one face-index array each."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(V)
    rows = np.repeat(F[:, 0], 2)
    cols = F[:, 1:].ravel()
    _, lab = connected_components(coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)), directed=False)
    face_lab = lab[F[:, 0]]
    order = np.argsort(face_lab, kind="stable")
    cuts = np.flatnonzero(np.diff(face_lab[order])) + 1
    return np.split(order, cuts)


def _rounded_box(lo, hi, roundness: float, n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """An upholstered block: a superellipsoid filling the box lo..hi, its edges rounded more
    as `roundness` (0..1) grows (0 is nearly a box)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    e = 0.1 + 0.5 * float(roundness)  # superellipsoid exponent: small = boxy
    u = np.linspace(-np.pi / 2, np.pi / 2, n)
    v = np.linspace(-np.pi, np.pi, 2 * n, endpoint=False)
    uu, vv = np.meshgrid(u, v, indexing="ij")

    def f(w):
        return np.sign(w) * np.abs(w) ** e

    x, y, z = f(np.cos(uu)) * f(np.cos(vv)), f(np.cos(uu)) * f(np.sin(vv)), f(np.sin(uu))
    unit = np.c_[x.ravel(), y.ravel(), z.ravel()]
    V = 0.5 * (lo + hi) + 0.5 * (hi - lo) * unit
    F, m = [], 2 * n
    for a in range(n - 1):
        for b in range(m):
            p, q = a * m + b, a * m + (b + 1) % m
            F += [[p, q + m, p + m], [p, q, q + m]]
    return V, np.asarray(F, np.int32)


def _bar(p0, p1, thickness: float, z0: float) -> tuple[np.ndarray, np.ndarray]:
    """A horizontal bar of square section from p0 to p1 (x, y) with its underside at z0."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    V, F = _box([0.0, -thickness / 2, 0.0], [1.0, thickness / 2, thickness])
    d = p1 - p0
    length = float(np.hypot(*d))
    c, s = d / max(length, 1e-9)
    V = V * [length, 1.0, 1.0]
    V = np.c_[p0[0] + c * V[:, 0] - s * V[:, 1], p0[1] + s * V[:, 0] + c * V[:, 1], z0 + V[:, 2]]
    return V, F


def _part_boxes(V, F, parts):
    lo = np.array([V[np.unique(F[p])].min(0) for p in parts])
    hi = np.array([V[np.unique(F[p])].max(0) for p in parts])
    return lo, hi


def _legs(lo, hi, below: float) -> np.ndarray:
    """Indices of the parts that are legs: on the floor, thin, ending below `below`."""
    ext = hi - lo
    return np.flatnonzero((lo[:, 2] < 0.03) & (hi[:, 2] < below) & (ext[:, 2] > 0.15)
                          & (np.max(ext[:, :2], axis=1) < 0.12))


def _rails(lo, hi, below: float) -> np.ndarray:
    """Indices of the parts that are rails: horizontal bars off the floor, under `below`."""
    ext = hi - lo
    return np.flatnonzero((lo[:, 2] > 0.04) & (hi[:, 2] < below) & (ext[:, 2] < 0.07)
                          & (np.max(ext[:, :2], axis=1) > 0.2) & (np.min(ext[:, :2], axis=1) < 0.07))


def _thicken(V, F, parts, rng) -> np.ndarray:
    """Per part: its thin dimensions (under 60% of its longest) scaled by 0.75-1.35 and the
    others by 0.98-1.02, about the part's centre (the piece's size, and so its label, kept)."""
    V = V.copy()
    for p in parts:
        vi = np.unique(F[p])
        if len(vi) < 4:
            continue
        pts = V[vi]
        c = 0.5 * (pts.min(0) + pts.max(0))
        ext = np.ptp(pts, axis=0)
        thin = ext < 0.6 * ext.max()
        scale = np.where(thin, rng.uniform(0.75, 1.35, 3), rng.uniform(0.98, 1.02, 3))
        V[vi] = c + (pts - c) * scale
        if pts[:, 2].min() < 0.01:  # a part on the floor stays on it
            V[vi, 2] += pts[:, 2].min() - V[vi, 2].min()
    return V


def _swivel_base(V, F, parts, plo, phi, zs: float, rng):
    """An office chair's base in place of the legs: every leg (a thin part on the floor) cut
    short under the seat (its vertices below it raised to it), then a column, five spokes and
    castors. None where the piece has no legs."""
    legs = _legs(plo, phi, np.inf)
    if len(legs) < 3:
        return None
    V = V.copy()
    cut = zs - 0.03
    for i in legs:
        vi = np.unique(F[parts[i]])
        V[vi, 2] = np.maximum(V[vi, 2], cut)
    r = rng.uniform(0.26, 0.34)
    pieces = [(V, F), _cylinder(rng.uniform(0.025, 0.04), 0.08, cut, n=12)]
    a0 = rng.uniform(0, 2 * np.pi)
    for k in range(5):
        a = a0 + 2 * np.pi * k / 5
        end = np.array([r * np.cos(a), r * np.sin(a)])
        pieces.append(_bar([0.0, 0.0], end, 0.04, 0.06))
        pieces.append(_cylinder(0.03, 0.0, 0.06, tuple(end), n=8))
    return pieces


def _upholstery(V, F, zs: float, slo, shi, rng):
    """A rounded seat block and a padded back: upholstered, as no template is."""
    th = rng.uniform(0.05, 0.12)
    seat = _rounded_box([slo[0] - 0.01, slo[1] - 0.02, zs - 0.02], [shi[0] + 0.01, shi[1], zs + th], rng.random())
    out = [seat]
    hi = V.max(0)
    back = V[(V[:, 1] > hi[1] - 0.12) & (V[:, 2] > zs + 0.1)]
    if len(back) > 3:
        blo, bhi = back.min(0), back.max(0)
        d = rng.uniform(0.04, 0.1)
        out.append(_rounded_box([blo[0], blo[1] - d, max(blo[2], zs + th)], [bhi[0], bhi[1] + 0.01, bhi[2]],
                                rng.random()))
    return out


def _clothes(V, zs: float, rng):
    """A jacket over the back: a thin sheet on each side of the back's top and one over it."""
    hi = V.max(0)
    back = V[V[:, 1] > hi[1] - 0.12]
    if len(back) < 3:
        return []
    blo, bhi = back.min(0), back.max(0)
    w = min(0.5 * (bhi[0] - blo[0]), rng.uniform(0.15, 0.28))  # half its width
    cx = rng.uniform(-0.05, 0.05)
    top, drop = bhi[2], rng.uniform(0.25, 0.5)
    zlow = max(zs + 0.02, top - drop)
    return [_box([cx - w, blo[1] - 0.03, zlow], [cx + w, blo[1] - 0.015, top + 0.01]),
            _box([cx - w, bhi[1] + 0.015, zlow - 0.05], [cx + w, bhi[1] + 0.03, top + 0.01]),
            _box([cx - w, blo[1] - 0.03, top], [cx + w, bhi[1] + 0.03, top + 0.015])]


def vary_piece(V, F, group: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """A template mesh varied beyond its template, for training and test sets (datagen
    --variation): chairs get some of armrests / a cushion / a headrest / castors (vary_chair),
    upholstered seat and back, an office swivel base, per-part thickness, an extra or a missing
    rail, a bag on the seat, clothes over the back; tables a drawer unit or things on the top
    (vary_table), a drawer pedestal on the floor, per-part thickness, an extra or a missing rail.
    The piece keeps its size, so its label (the template's class and parameters) stays; it
    stands on z = 0. Returns (V, F, the changes applied, names of CHAIR_/TABLE_CHANGES)."""
    V, F = np.asarray(V, float), np.asarray(F, np.int64)
    changes = CHAIR_CHANGES if group == "chairs" else TABLE_CHANGES
    pick = rng.random(len(changes)) < (0.3 if group == "chairs" else 0.35)
    if not pick.any():
        pick[int(rng.integers(len(changes)))] = True
    chosen = [c for c, p in zip(changes, pick) if p]
    parts = parts_of(V, F)
    plo, phi = _part_boxes(V, F, parts)
    top = V[:, 2].max()
    zs = (seat_height(V, F) or 0.45) if group == "chairs" else top
    near = V[np.abs(V[:, 2] - zs) < 0.03]
    slo, shi = (near.min(0), near.max(0)) if len(near) else (V.min(0), V.max(0))
    applied: list[str] = []
    base_F = F
    extra: list = []
    if "missing_rail" in chosen:
        rails = _rails(plo, phi, zs - 0.05 if group == "chairs" else top - 0.08)
        if len(rails):
            drop = np.zeros(len(F), bool)
            drop[parts[int(rng.choice(rails))]] = True
            base_F = F[~drop]
            applied.append("missing_rail")
    if "thickness" in chosen:
        V = _thicken(V, F, parts, rng)
        applied.append("thickness")
    legs = _legs(plo, phi, zs + 0.01 if group == "chairs" else top - 0.02)
    if "extra_rail" in chosen and len(legs) >= 2:
        a, b = rng.choice(legs, 2, replace=False)
        ca, cb = 0.5 * (plo[a] + phi[a]), 0.5 * (plo[b] + phi[b])
        extra.append(_bar(ca[:2], cb[:2], rng.uniform(0.015, 0.03), rng.uniform(0.08, 0.3)))
        applied.append("extra_rail")
    pieces = [(V, base_F)]
    if "swivel_base" in chosen:
        swivel = _swivel_base(V, F, parts, plo, phi, zs, rng) if base_F is F else None
        if swivel is not None:  # (not with a rail gone: the parts' face ids are the whole mesh's)
            pieces = swivel
            applied.append("swivel_base")
    if "upholstery" in chosen:
        extra += _upholstery(V, F, zs, slo, shi, rng)
        applied.append("upholstery")
    if "bag" in chosen:
        Vb, Fb = other_shape("bag", rng)
        Vb = Vb * rng.uniform(0.5, 0.8)
        Vb[:, :2] += [rng.uniform(slo[0] + 0.1, shi[0] - 0.1) if shi[0] - slo[0] > 0.2 else 0.0,
                      rng.uniform(slo[1] + 0.05, shi[1] - 0.15) if shi[1] - slo[1] > 0.2 else 0.0]
        Vb[:, 2] += zs
        extra.append((Vb, Fb))
        applied.append("bag")
    if "clothes" in chosen:
        c = _clothes(V, zs, rng)
        extra += c
        applied += ["clothes"] if c else []
    if "pedestal" in chosen:  # a drawer unit on castors under one end of the top
        w = rng.uniform(0.3, 0.42)
        side = rng.choice([-1, 1])
        lo, hi = V.min(0), V.max(0)
        if hi[0] - lo[0] > 2.5 * w:
            x0 = hi[0] - 0.1 - w if side > 0 else lo[0] + 0.1
            h = top - rng.uniform(0.08, 0.2)
            extra.append(_box([x0, lo[1] + 0.05, 0.05], [x0 + w, min(hi[1] - 0.05, lo[1] + 0.6), h]))
            extra += [_cylinder(0.025, 0.0, 0.05, (x, lo[1] + y), n=8) for x in (x0 + 0.04, x0 + w - 0.04)
                      for y in (0.09, 0.5)]
            applied.append("pedestal")
    Vv, Fv = _merge(pieces + extra)
    if "arms_cushion_headrest_castors" in chosen:
        Vv, Fv = vary_chair(Vv, Fv, rng)
        applied.append("arms_cushion_headrest_castors")
    if "drawers_things" in chosen:
        Vv, Fv = vary_table(Vv, Fv, rng)
        applied.append("drawers_things")
    if not applied:  # what was drawn did not apply (no rail to remove, no legs to swap)
        Vv, applied = _thicken(Vv, Fv, parts_of(Vv, Fv), rng), ["thickness"]
    Vv = Vv.copy()
    Vv[:, 2] -= Vv[:, 2].min()  # castors lift it, a thinner part may not reach the floor: it stands on z = 0
    return Vv, Fv.astype(np.int32), applied


# ------------------------------------------------- furniture the templates miss (the gate's training)
#: Furniture beyond the templates' kinds and sizes (gate_piece), each with its group: a stool is a chair.
GATE_PIECES = {"stool": "chairs", "bar_stool": "chairs", "step_stool": "chairs", "boxy_armchair": "chairs",
               "coffee_table": "tables", "side_table": "tables"}
#: Children's furniture: a template scaled uniformly by a factor in this range (child_scale).
CHILD_SCALE = (0.5, 0.8)


def _strut(p0, p1, radius: float, n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """A capped cylinder of the given radius from point p0 to point p1 (any direction)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    V, F = _cylinder(radius, 0.0, length, n=n)
    a = axis / max(length, 1e-12)
    v, c = np.cross([0.0, 0.0, 1.0], a), float(a[2])
    if np.linalg.norm(v) < 1e-9:  # along z already (or against it)
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:  # Rodrigues: the rotation taking z onto the axis
        K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        R = np.eye(3) + K + K @ K / (1.0 + c)
    return V @ R.T + p0, F


def stool(rng: np.random.Generator, kind: str = "stool") -> tuple[np.ndarray, np.ndarray]:
    """A stool without a back: a round or square seat 0.2-0.45 m across on 3-4 straight or
    splayed legs. kind 'stool' 0.42-0.55 m high (rungs or none), 'bar_stool' 0.6-0.8 m with a
    foot ring (or rungs) at 0.22-0.35 m, 'step_stool' 0.3-0.45 m: legs or, half the time, two
    side panels with a lower step in front. Standing on z = 0, centred on the origin."""
    h = {"stool": (0.42, 0.55), "bar_stool": (0.6, 0.8), "step_stool": (0.3, 0.45)}[kind]
    h = rng.uniform(*h)
    round_seat = rng.random() < 0.5
    size = rng.uniform(0.25, 0.45) if round_seat else rng.uniform(0.2, 0.42)
    th = rng.uniform(0.02, 0.05)
    if round_seat:
        parts = [_cylinder(size / 2, h - th, h, n=20)]
    else:
        parts = [_box([-size / 2, -size / 2, h - th], [size / 2, size / 2, h])]
    if kind == "step_stool" and rng.random() < 0.5:  # side panels and a lower step, as a kitchen step stool
        d = max(size, rng.uniform(0.3, 0.42))
        w, pt = size / 2, rng.uniform(0.015, 0.03)
        parts = [_box([-w, -d / 2 + 0.12, h - th], [w, d / 2, h])]  # the top step, set back
        parts += [_box([-w, -d / 2, 0.0], [-w + pt, d / 2, h - th]), _box([w - pt, -d / 2, 0.0], [w, d / 2, h - th])]
        zs = rng.uniform(0.4, 0.55) * h
        parts.append(_box([-w + pt, -d / 2, zs - th], [w - pt, -d / 2 + 0.15, zs]))  # the lower step
        return _merge(parts)
    n_legs = 3 if rng.random() < 0.35 else 4
    r_top = rng.uniform(0.55, 0.85) * size / 2
    splay = 0.0 if rng.random() < 0.4 else np.tan(np.radians(rng.uniform(4.0, 14.0))) * h
    r_bot = r_top + splay
    lr = rng.uniform(0.012, 0.025)
    a0 = rng.uniform(0, 2 * np.pi) if round_seat else np.pi / 4  # a square seat's legs under its corners
    angles = a0 + 2 * np.pi * np.arange(n_legs) / n_legs
    feet = np.c_[r_bot * np.cos(angles), r_bot * np.sin(angles), np.zeros(n_legs)]
    tops = np.c_[r_top * np.cos(angles), r_top * np.sin(angles), np.full(n_legs, h - th)]
    parts += [_strut(f, t, lr) for f, t in zip(feet, tops)]

    def at(z):  # the legs' centres at height z
        return feet + (tops - feet) * (z / (h - th))

    ring = kind == "bar_stool" and rng.random() < 0.7
    if ring:  # a foot ring: a polygon of thin struts round the legs
        zr = rng.uniform(0.22, 0.35)
        rr = np.linalg.norm(at(zr)[0, :2]) + lr
        b = np.linspace(0, 2 * np.pi, 17)
        pts = np.c_[rr * np.cos(b), rr * np.sin(b), np.full(17, zr)]
        parts += [_strut(pts[i], pts[i + 1], rng.uniform(0.007, 0.012), n=6) for i in range(16)]
    elif kind != "step_stool" and rng.random() < 0.5:  # rungs between neighbouring legs
        zr = rng.uniform(0.15, 0.3) if kind == "stool" else rng.uniform(0.22, 0.35)
        c = at(zr)
        parts += [_strut(c[i], c[(i + 1) % n_legs], rng.uniform(0.008, 0.014), n=6) for i in range(n_legs)]
    V, F = _merge(parts)
    V = V.copy()
    V[:, 2] -= V[:, 2].min()  # the struts' caps reach a little below the floor
    return V, F


def low_table(rng: np.random.Generator, side: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A coffee table (a top 0.8-1.4 x 0.45-0.8 m or round 0.6-1.0 m, 0.3-0.45 m high) or, side:
    a side table (a top 0.35-0.6 m, 0.45-0.7 m high), on four legs (a shelf under them
    sometimes), two trestle ends, or a pedestal; an apron under the top sometimes."""
    h = rng.uniform(0.45, 0.7) if side else rng.uniform(0.3, 0.45)
    round_top = rng.random() < (0.4 if side else 0.25)
    if side:
        L = W = rng.uniform(0.35, 0.6)
        if not round_top and rng.random() < 0.5:
            W = L * rng.uniform(0.7, 1.0)
    else:
        L, W = (rng.uniform(0.6, 1.0),) * 2 if round_top else (rng.uniform(0.8, 1.4), rng.uniform(0.45, 0.8))
    th = rng.uniform(0.02, 0.06)
    parts = [_cylinder(L / 2, h - th, h, n=24) if round_top else _box([-L / 2, -W / 2, h - th], [L / 2, W / 2, h])]
    legs = str(rng.choice(["four", "pedestal"] if round_top else ["four", "four", "trestle", "pedestal"]))
    zl = h - th
    if legs == "four":
        t = rng.uniform(0.03, 0.06)
        inset = rng.uniform(0.02, 0.08)
        if round_top:
            r = L / 2 - inset - t
            xy = [(r * np.cos(a), r * np.sin(a)) for a in np.pi / 4 + np.pi / 2 * np.arange(4)]
        else:
            xy = [(sx * (L / 2 - inset - t / 2), sy * (W / 2 - inset - t / 2)) for sx in (-1, 1) for sy in (-1, 1)]
        parts += [_box([x - t / 2, y - t / 2, 0.0], [x + t / 2, y + t / 2, zl]) for x, y in xy]
        if rng.random() < 0.4:  # an apron under the top
            a = rng.uniform(0.04, 0.1)
            e = np.abs(np.asarray(xy)).max(0)
            parts.append(_box([-e[0], -e[1], zl - a], [e[0], e[1], zl]))
        if not round_top and rng.random() < 0.3:  # a shelf between the legs
            zs = rng.uniform(0.06, 0.15)
            e = np.abs(np.asarray(xy)).max(0)
            parts.append(_box([-e[0], -e[1], zs], [e[0], e[1], zs + 0.02]))
    elif legs == "trestle":  # a plank (or an A-frame of two) across the width near each end
        t = rng.uniform(0.03, 0.07)
        for sx in (-1, 1):
            x = sx * (L / 2 - rng.uniform(0.05, 0.15))
            if rng.random() < 0.5:
                parts.append(_box([x - t / 2, -W / 2 + 0.03, 0.0], [x + t / 2, W / 2 - 0.03, zl]))
            else:
                foot = W / 2 - 0.03
                for sy in (-1, 1):
                    parts.append(_strut([x, sy * foot, 0.0], [x, sy * 0.1 * W, zl], t / 2))
                parts.append(_box([x - t / 2, -foot, 0.0], [x + t / 2, foot, 0.03]))
        if rng.random() < 0.6:  # a stretcher between the ends
            parts.append(_box([-L / 2 + 0.1, -0.02, rng.uniform(0.05, 0.15)], [L / 2 - 0.1, 0.02, 0.2]))
    else:  # a column on a disc or a cross of feet
        cr = rng.uniform(0.03, 0.08)
        parts.append(_cylinder(cr, 0.0, zl, n=12))
        base = rng.uniform(0.35, 0.45) * min(L, W)
        if rng.random() < 0.5:
            parts.append(_cylinder(base, 0.0, rng.uniform(0.015, 0.04), n=20))
        else:
            parts += [_bar([0.0, 0.0], [base * np.cos(a), base * np.sin(a)], 0.04, 0.0)
                      for a in rng.uniform(0, np.pi / 2) + np.pi / 2 * np.arange(4)]
    V, F = _merge(parts)
    V = V.copy()
    V[:, 2] -= V[:, 2].min()
    return V, F


def boxy_armchair(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A square-edged armchair: a low seat (0.33-0.45 m) in a box of arms as high as the back
    or lower, on a plinth or short feet; front towards -y, on z = 0, centred on the origin."""
    w, d = rng.uniform(0.6, 0.95), rng.uniform(0.65, 0.95)
    zs, back_top = rng.uniform(0.33, 0.45), rng.uniform(0.62, 0.9)
    arm_w, back_d = rng.uniform(0.1, 0.25), rng.uniform(0.1, 0.25)
    arm_top = back_top - rng.uniform(0.0, 0.1) if rng.random() < 0.5 else rng.uniform(zs + 0.15, back_top)
    foot = rng.uniform(0.03, 0.12) if rng.random() < 0.5 else 0.0
    x0, x1, y0, y1 = -w / 2, w / 2, -d / 2, d / 2
    parts = [_box([x0 + arm_w, y0, foot], [x1 - arm_w, y1 - back_d, zs]),  # seat block with its cushion
             _box([x0, y1 - back_d, foot], [x1, y1, back_top])]  # back
    parts += [_box([xa, y0, foot], [xb, y1, arm_top]) for xa, xb in ((x0, x0 + arm_w), (x1 - arm_w, x1))]
    if foot:
        s = rng.uniform(0.02, 0.04)
        parts += [_box([x - s, y - s, 0.0], [x + s, y + s, foot])
                  for x in (x0 + 0.05, x1 - 0.05) for y in (y0 + 0.05, y1 - 0.05)]
    return _merge(parts)


def gate_piece(name: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One of GATE_PIECES, drawn from rng (template frame)."""
    if name in ("stool", "bar_stool", "step_stool"):
        return stool(rng, name)
    if name in ("coffee_table", "side_table"):
        return low_table(rng, side=name == "side_table")
    if name == "boxy_armchair":
        return boxy_armchair(rng)
    raise ValueError(f"unknown furniture piece {name!r}")


def child_scale(V, F, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """A template scaled uniformly by CHILD_SCALE (children's furniture), still on z = 0 and
    centred: (V, F, the factor)."""
    V = np.asarray(V, float)
    s = float(rng.uniform(*CHILD_SCALE))
    c = 0.5 * (V.min(0) + V.max(0))
    c[2] = V[:, 2].min()
    return (V - c) * s, np.asarray(F, np.int32), s
