"""Clutter: a shelf with books and a cabinet against the walls, stacks of boxes on the
floor. Each adds its mesh parts (label -1) and its footprint to the layout."""
from __future__ import annotations

import numpy as np

from .common import _FURNITURE_MATERIALS, MATERIALS, WALL_CLEARANCE, pose_matrix
from .layout import _box, _Layout, _Rect


def _against_wall(L: _Layout, width: float, depth: float, gap: float = 0.02, tries: int = 40):
    """A footprint of (width along the wall, depth) against a random wall -> (rect, yaw_deg, n) or None."""
    rng = L.rng
    for _ in range(tries):
        side = L.walls[int(rng.integers(len(L.walls)))]
        mid, n, tan, length = L.wall_frame(side)
        if width > length - 0.4:
            continue
        u = rng.uniform(-0.5 * length + 0.5 * width + 0.05, 0.5 * length - 0.5 * width - 0.05)
        c = mid + tan * u + n * (gap + depth / 2)
        yaw = float(np.degrees(np.arctan2(tan[1], tan[0])))
        rect = _Rect(c, np.array([width / 2, depth / 2]), np.radians(yaw))
        if L.inside(rect, clearance=0.0) and L.free(rect):
            return rect, yaw, n
    return None


def _add_shelf(L: _Layout) -> bool:
    rng = L.rng
    width, depth, height = rng.uniform(0.6, 1.6), rng.uniform(0.28, 0.45), rng.uniform(1.2, min(2.1, L.H - 0.2))
    got = _against_wall(L, width, depth)
    if got is None:
        return False
    rect, yaw, _n = got
    mat = MATERIALS[str(rng.choice(["white", "oak", "walnut", "steel", "black"]))]
    th = 0.02
    c3 = np.array([rect.center[0], rect.center[1], 0.0])
    R = pose_matrix(c3, yaw)

    def local_box(cx, cy, cz, sx, sy, sz, material=mat, kind="shelf"):
        c = R[:3, :3] @ np.array([cx, cy, cz]) + c3
        V, F = _box(c, (sx, sy, sz), yaw)
        L.add_part(V, F, -1, kind, material)

    # local frame (pose_matrix(yaw)): +x along the wall, +y the wall's inward normal
    back = -(depth / 2 - th / 2)
    hw = width / 2
    local_box(-hw + th / 2, 0, height / 2, th, depth, height)
    local_box(hw - th / 2, 0, height / 2, th, depth, height)
    local_box(0, back, height / 2, width - 2 * th, th, height)
    n_boards = int(rng.integers(3, 6))
    levels = np.linspace(0.06, height - th / 2, n_boards + 1)
    for z in levels:
        local_box(0, 0, z, width - 2 * th, depth, th)
    books = 0
    for z0, z1 in zip(levels[:-1], levels[1:]):
        x = -hw + th + rng.uniform(0.0, 0.1)
        while x < hw - th - 0.05 and rng.random() < 0.93:
            bw = rng.uniform(0.02, 0.08) if rng.random() < 0.8 else rng.uniform(0.1, 0.25)
            if x + bw > hw - th:
                break
            bh = min(rng.uniform(0.15, 0.32), z1 - z0 - th - 0.01)
            bd = rng.uniform(0.6, 0.95) * (depth - th)
            if bh > 0.05 and rng.random() < 0.8:
                col = MATERIALS[str(rng.choice(_FURNITURE_MATERIALS))]
                local_box(x + bw / 2, -depth / 2 + th + bd / 2, z0 + th / 2 + bh / 2, bw, bd, bh,
                          material=col, kind="books")
                books += 1
            x += bw + rng.uniform(0.0, 0.02)
            if rng.random() < 0.06:
                x += rng.uniform(0.1, 0.3)  # a gap in the row
    L.rects.append((rect, "shelf"))
    L.clutter.append({"kind": "shelf", **rect.to_json(), "height": float(height), "boards": n_boards + 1,
                      "books": books})
    return True


def _add_cabinet(L: _Layout) -> bool:
    rng = L.rng
    width, depth, height = rng.uniform(0.4, 1.2), rng.uniform(0.4, 0.6), rng.uniform(0.7, 1.3)
    got = _against_wall(L, width, depth)
    if got is None:
        return False
    rect, yaw, _n = got
    mat = MATERIALS[str(rng.choice(["white", "steel", "oak", "grey_fabric"]))]
    V, F = _box([rect.center[0], rect.center[1], 0.05 + height / 2], [width, depth, height], yaw)
    L.add_part(V, F, -1, "cabinet", mat)
    V, F = _box([rect.center[0], rect.center[1], 0.025], [width - 0.04, depth - 0.06, 0.05], yaw)
    L.add_part(V, F, -1, "cabinet", MATERIALS["black"])
    L.rects.append((rect, "cabinet"))
    L.clutter.append({"kind": "cabinet", **rect.to_json(), "height": float(height + 0.05)})
    return True


def _add_box_stack(L: _Layout) -> bool:
    """1-3 boxes stacked on the floor, near a wall or a corner (or anywhere, sometimes)."""
    rng = L.rng
    sx, sy, sz = rng.uniform(0.25, 0.65), rng.uniform(0.25, 0.55), rng.uniform(0.2, 0.5)
    for _ in range(40):
        if rng.random() < 0.75:
            side = L.walls[int(rng.integers(len(L.walls)))]
            mid, n, tan, length = L.wall_frame(side)
            u = rng.uniform(-0.5 * length + 0.4, 0.5 * length - 0.4)
            c = mid + tan * u + n * (WALL_CLEARANCE + 0.5 * max(sx, sy) + rng.uniform(0.0, 0.3))
            yaw = float(np.degrees(np.arctan2(tan[1], tan[0])) + rng.normal(0, 8))
        else:
            c = rng.uniform([-L.W / 2, -L.D / 2], [L.W / 2, L.D / 2])
            yaw = float(rng.uniform(-180, 180))
        rect = _Rect(c, np.array([sx / 2, sy / 2]), np.radians(yaw))
        if L.inside(rect) and L.free(rect):
            break
    else:
        return False
    kind = str(rng.choice(["cardboard", "cardboard", "crate"]))
    boxes, z = [], 0.0
    n = int(rng.choice([1, 1, 2, 2, 3]))
    bx, by, bz = sx, sy, sz
    for k in range(n):
        if kind == "cardboard":
            col = np.clip(np.asarray(MATERIALS["cardboard"]) * rng.uniform(0.85, 1.15), 0, 1)
        else:
            col = MATERIALS[str(rng.choice(["blue", "red", "green", "black", "grey_fabric"]))]
        off = rng.uniform(-1, 1, 2) * 0.5 * (np.array([sx, sy]) - np.array([bx, by]))
        cs, sn = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
        cxy = c + np.array([cs * off[0] - sn * off[1], sn * off[0] + cs * off[1]])
        byaw = yaw + (rng.normal(0, 5) if k else 0.0)
        V, F = _box([cxy[0], cxy[1], z + bz / 2], [bx, by, bz], byaw)
        L.add_part(V, F, -1, "box", col)
        boxes.append({"center": [float(cxy[0]), float(cxy[1]), float(z + bz / 2)],
                      "size": [float(bx), float(by), float(bz)], "yaw_deg": float(byaw), "kind": kind})
        z += bz
        bx, by, bz = bx * rng.uniform(0.6, 0.95), by * rng.uniform(0.6, 0.95), rng.uniform(0.15, 0.45)
        if byaw != yaw:  # a turned box must stay inside the base footprint
            bx, by = bx * 0.9, by * 0.9
    L.rects.append((rect, "boxes"))
    L.clutter.append({"kind": "boxes", **rect.to_json(), "boxes": boxes})
    return True
