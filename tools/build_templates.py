"""Build the parametric templates as geometry-node groups and write the asset .blend files.

    .venv/bin/python -m tools.build_templates            # writes templates_blend/*.blend
    .venv/bin/python -m tools.build_templates --out DIR  # somewhere else (used by the test)

Class names, parameter names, order, ranges and defaults come from
templates_blend/registry.json; this file only says what shape each class is.
Conventions: metres, Z up, the piece stands on z = 0 with its footprint centred
on the origin, a chair's front faces -Y; a table's length runs along X.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import uuid

import bpy

from scan_to_cad.addon.registry import load_registry
from scan_to_cad.tools.gn_dsl import Graph

CATALOGS = {"chairs": "Scan to CAD/Chairs", "tables": "Scan to CAD/Tables", "robot": "Scan to CAD/Robot"}
# Stable catalog ids so a rebuild gives the same files.
CATALOG_IDS = {k: str(uuid.uuid5(uuid.NAMESPACE_URL, "scan_to_cad/" + k)) for k in CATALOGS}

MATERIALS = {
    "wood": (0.55, 0.36, 0.20, 0.6),
    "metal": (0.72, 0.74, 0.77, 0.35),
    "fabric": (0.16, 0.27, 0.42, 0.8),
    "plastic": (0.12, 0.12, 0.13, 0.5),
    "robot": (0.92, 0.45, 0.08, 0.4),
}


def make_materials() -> dict[str, bpy.types.Material]:
    mats = {}
    for kind, (r, g, b, rough) in MATERIALS.items():
        name = f"S2C_{kind.capitalize()}"
        m = bpy.data.materials.get(name) or bpy.data.materials.new(name)
        m.use_nodes = True
        bsdf = m.node_tree.nodes.get("Principled BSDF")
        bsdf.inputs["Base Color"].default_value = (r, g, b, 1.0)
        bsdf.inputs["Roughness"].default_value = rough
        bsdf.inputs["Metallic"].default_value = 1.0 if kind == "metal" else 0.0
        m.diffuse_color = (r, g, b, 1.0)  # Workbench / viewport colour
        mats[kind] = m
    return mats


# ---------------------------------------------------------------- furniture

def chair_1(g: Graph, p, M):
    """Sled chair: seat and back carried by two U-shaped tube runners."""
    S, D, UL, LL, H = p["p_seat"], p["u_shape_dia"], p["u_loc"], p["leg_loc"], p["leg_high"]
    r = D * 0.5
    t = 0.03
    parts = [g.box((S, S, t), (0, 0, H - t / 2), M["plastic"])]
    back_top = H + 0.42
    for sx in (-1, 1):
        x = sx * (S / 2 - UL)
        yf, yb = -(S / 2 - LL), S / 2 - LL
        parts += [
            g.segment((x, yf, r), (x, yb, r), r, M["metal"]),            # floor runner
            g.segment((x, yf, r), (x, yf, H - t), r, M["metal"]),        # front leg
            g.segment((x, yb, r), (x, yb, back_top), r, M["metal"]),     # back leg / back post
            g.sphere(r, (x, yf, r), M["metal"]),
            g.sphere(r, (x, yb, r), M["metal"]),
        ]
    back_w = (S - 2 * UL) + D
    parts.append(g.box((back_w, 0.02, 0.26), (0, S / 2 - LL + r + 0.01, back_top - 0.13), M["plastic"]))
    return parts


def chair_2(g: Graph, p, M):
    """Four-legged chair: straight back legs rising into the back, spindles, low side rails."""
    SR, SL, W, BH, FH = (p["sideRails_length"], p["seat_length"], p["width"], p["backlegs_high"],
                         p["frontLegs_high"])
    t, leg = 0.03, 0.04
    x = W / 2 - leg
    parts = [g.box((W, SL, t), (0, 0, FH - t / 2), M["wood"])]
    for sx in (-1, 1):
        parts += [
            g.box((leg, leg, FH - t), (sx * x, -SR / 2, (FH - t) / 2), M["wood"]),
            g.box((leg, leg, BH), (sx * x, SR / 2, BH / 2), M["wood"]),
            g.box((0.025, SR, 0.03), (sx * x, 0, 0.16), M["wood"]),          # side rail
        ]
    parts.append(g.box((2 * x + leg, 0.025, 0.06), (0, SR / 2, BH - 0.03), M["wood"]))  # top rail
    spindle = BH - 0.06 - FH
    for fx in (-0.25, 0.0, 0.25):
        parts.append(g.cylinder(0.011, spindle, (fx * W, SR / 2, FH + spindle / 2), M["wood"], vertices=10))
    return parts


def chair_3(g: Graph, p, M):
    """Chair with back legs raked backwards above the seat and a solid back rail."""
    L, W, H, T, BR, A = p["length"], p["width"], p["leg_high"], p["total_high"], p["back_rails_high"], p["back_leg_angle"]
    t, leg = 0.035, 0.035
    x = W / 2 - 0.03
    yb = L / 2 - 0.03
    seat_bot = H - t
    tanA = g.fn("TANGENT", A)
    parts = [g.box((W, L, t), (0, 0, H - t / 2), M["wood"])]
    top_y = yb + (T - seat_bot) * tanA
    for sx in (-1, 1):
        parts += [
            g.box((leg, leg, seat_bot), (sx * x, -yb, seat_bot / 2), M["wood"]),
            g.box((leg, leg, seat_bot), (sx * x, yb, seat_bot / 2), M["wood"]),
            g.segment((sx * x, yb, seat_bot), (sx * x, top_y, T), leg / 2, M["wood"], square=True),
        ]
    rail_z = T - BR / 2
    rail_y = yb + (rail_z - seat_bot) * tanA
    parts.append(g.box((2 * x + leg, 0.025, BR), (0, rail_y, rail_z), M["wood"], rotation=(-A, 0.0, 0.0)))
    return parts


def chair_4(g: Graph, p, M):
    """Swivel chair: rounded seat on a column with five star feet, back on a support bar."""
    W, F, R, H, U, UD = p["width_seat"], p["fillet_seat"], p["rail_seat"], p["high"], p["u_len"], p["u_dis"]
    parts = [
        g.rounded_slab(W, W, R, F, (0, 0, H - R), M["fabric"]),
        g.cylinder(0.025, H - R - 0.06, (0, 0, 0.06 + (H - R - 0.06) / 2), M["metal"]),
        g.cylinder(0.05, 0.04, (0, 0, 0.08), M["plastic"], vertices=20),
    ]
    foot = g.join([
        g.box((U, 0.045, 0.03), (U / 2, 0, 0.075), M["plastic"]),
        g.sphere(0.025, (U - 0.02, 0, 0.025), M["plastic"]),
        g.cylinder(0.006, 0.03, (U - 0.02, 0, 0.05), M["plastic"], vertices=8),
    ])
    for k in range(5):
        parts.append(g.transform(foot, (0, 0, 0), (0.0, 0.0, math.radians(90 + 72 * k))))
    bar_h = UD + R
    parts.append(g.box((0.05, 0.02, bar_h), (0, W / 2 + 0.01, H - R + bar_h / 2), M["metal"]))
    back_h = 0.28
    parts.append(g.rounded_slab(W * 0.9, back_h, 0.04, 0.06, (0, W / 2 + 0.02, H + UD - back_h / 2),
                                M["fabric"], rotation=(-math.pi / 2, 0.0, 0.0)))
    return parts


def table_1(g: Graph, p, M):
    """Four tapered round legs under an apron of rails set back from the top's edges."""
    L, W, BG, SG, RH, R1, R2, LH = (p["length"], p["width"], p["back_railgap"], p["side_railgap"],
                                    p["rail_high"], p["leg_radius_1"], p["leg_radius_2"], p["leg_high"])
    t = 0.03
    xl, yl = L / 2 - SG - R1, W / 2 - BG - R1
    parts = [g.box((L, W, t), (0, 0, LH + t / 2), M["wood"])]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(g.cylinder(R1, LH, (sx * xl, sy * yl, LH / 2), M["wood"], radius_bottom=R2))
    for s in (-1, 1):
        parts.append(g.box((2 * xl, 0.02, RH), (0, s * (W / 2 - BG - 0.01), LH - RH / 2), M["wood"]))
        parts.append(g.box((0.02, 2 * yl, RH), (s * (L / 2 - SG - 0.01), 0, LH - RH / 2), M["wood"]))
    return parts


def table_2(g: Graph, p, M):
    """Trestle table: two H-shaped trestles joined by a stretcher."""
    UL, UW, DL, DW, LH, LD, LDia = (p["upLength"], p["upWidth"], p["downLength"], p["downWidth"],
                                    p["legHigh"], p["legDis"], p["legDia"])
    t = 0.04
    parts = [g.box((UL, UW, t), (0, 0, LH + t / 2), M["wood"])]
    leg_len = LH - 0.10
    beam = g.fn("MAXIMUM", 0.07, LDia + 0.01)  # feet and cleats are never thinner than the legs
    for sx in (-1, 1):
        x = sx * DL / 2
        parts += [
            g.box((beam, DW, 0.05), (x, 0, 0.025), M["wood"]),            # foot
            g.box((beam, DW * 0.9, 0.05), (x, 0, LH - 0.025), M["wood"]),  # cleat under the top
            g.box((LDia * 0.8, LD, 0.06), (x, 0, 0.30), M["wood"]),       # mid rail
        ]
        for sy in (-1, 1):
            parts.append(g.box((LDia, LDia, leg_len), (x, sy * LD / 2, 0.05 + leg_len / 2), M["wood"]))
    parts.append(g.box((DL, 0.04, 0.06), (0, 0, 0.30), M["wood"]))        # stretcher
    return parts


def table_3(g: Graph, p, M):
    """Square pedestal table: one central column on a square base plate."""
    UL, DL, LH, LD = p["upLength"], p["downLength"], p["legHigh"], p["legDia"]
    return [
        g.box((UL, UL, 0.04), (0, 0, LH + 0.02), M["wood"]),
        g.cylinder(LD / 2, LH - 0.03, (0, 0, 0.03 + (LH - 0.03) / 2), M["metal"], vertices=24),
        g.box((DL, DL, 0.03), (0, 0, 0.015), M["metal"]),
    ]


def table_4(g: Graph, p, M):
    """Round top on two U-shaped tube frames with support bars below the top."""
    H, D, LDs, SD, UL, UD, ULc = (p["high"], p["dia"], p["leg_dis"], p["support_dis"], p["u_len"],
                                  p["u_dia"], p["u_loc"])
    r = UD / 2
    t = 0.03
    parts = [g.cylinder(D / 2, t, (0, 0, H - t / 2), M["wood"], vertices=48)]
    top_bot = H - t
    for sy in (-1, 1):
        y = sy * ULc
        parts.append(g.segment((-UL / 2, y, r), (UL / 2, y, r), r, M["metal"]))
        for sx in (-1, 1):
            parts.append(g.segment((sx * LDs / 2, y, r), (sx * LDs / 2, y, top_bot), r, M["metal"]))
    for sx in (-1, 1):
        parts.append(g.segment((sx * LDs / 2, -ULc, top_bot - SD), (sx * LDs / 2, ULc, top_bot - SD), r, M["metal"]))
    return parts


def table_5(g: Graph, p, M):
    """Rectangular top with rounded corners on four square legs set in from the corners."""
    W, L, H, R = p["width"], p["length"], p["high"], p["radius"]
    t, leg = 0.03, 0.05
    inset = 0.04 + 0.4 * R
    xl, yl = L / 2 - inset, W / 2 - inset
    parts = [g.rounded_slab(L, W, t, R, (0, 0, H - t), M["wood"])]
    lh = H - t
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(g.box((leg, leg, lh), (sx * xl, sy * yl, lh / 2), M["wood"]))
    for s in (-1, 1):
        parts.append(g.box((2 * xl, 0.02, 0.08), (0, s * yl, lh - 0.04), M["wood"]))
        parts.append(g.box((0.02, 2 * yl, 0.08), (s * xl, 0, lh - 0.04), M["wood"]))
    return parts


def table_6(g: Graph, p, M):
    """Round top on four legs splayed outwards by leg_angle, braced by a cross."""
    H, D, A, SD = p["high"], p["dia"], p["leg_angle"], p["support_dis"]
    t = 0.03
    r0 = 0.12
    hub_bot = H - t - 0.04
    tanA = g.fn("TANGENT", A)
    foot_r = r0 + hub_bot * tanA
    brace_r = r0 + (hub_bot - SD) * tanA
    parts = [
        g.cylinder(D / 2, t, (0, 0, H - t / 2), M["wood"], vertices=48),
        g.cylinder(r0 + 0.03, 0.04, (0, 0, hub_bot + 0.02), M["wood"], vertices=24),
    ]
    leg = g.join([
        g.segment((r0, 0, hub_bot), (foot_r, 0, 0.022 * g.fn("SINE", A)), 0.022, M["wood"]),
    ])
    for k in range(4):
        parts.append(g.transform(leg, (0, 0, 0), (0.0, 0.0, math.radians(45 + 90 * k))))
    for k in range(2):
        bar = g.segment((-brace_r, 0, SD), (brace_r, 0, SD), 0.015, M["wood"])
        parts.append(g.transform(bar, (0, 0, 0), (0.0, 0.0, math.radians(45 + 90 * k))))
    return parts


# ---------------------------------------------------------------- robot

def robot(g: Graph, p, M):
    """4-axis arm: A1 turret yaw on a square base, A2 shoulder, A3 elbow, A4 wrist pitch.
    Every link is built in its own joint frame (joint at the origin, link along +Z) and the
    chain is composed child-first, so each angle rotates exactly one joint."""
    A1, A2, A3, A4 = p["A1"], p["A2"], p["A3"], p["A4"]
    L1, L2 = 0.50, 0.40
    wrist = g.join([
        g.cylinder(0.045, 0.12, (0, 0, 0), M["metal"], rotation=(0.0, math.pi / 2, 0.0)),
        g.box((0.07, 0.06, 0.10), (0, 0, 0.07), M["robot"]),
        g.box((0.015, 0.03, 0.07), (0.025, -0.01, 0.155), M["metal"]),
        g.box((0.015, 0.03, 0.07), (-0.025, -0.01, 0.155), M["metal"]),
        g.box((0.05, 0.04, 0.02), (0, -0.04, 0.09), M["metal"]),  # tool flange: breaks the symmetry
    ])
    link2 = g.join([
        g.cylinder(0.06, 0.14, (0, 0, 0), M["metal"], rotation=(0.0, math.pi / 2, 0.0)),
        g.box((0.07, 0.07, L2), (0, 0, L2 / 2), M["robot"]),
        g.transform(wrist, (0, 0, L2), (-A4, 0.0, 0.0)),
    ])
    link1 = g.join([
        g.cylinder(0.07, 0.2, (0, 0, 0), M["metal"], rotation=(0.0, math.pi / 2, 0.0)),
        g.box((0.09, 0.09, L1), (0, 0, L1 / 2), M["robot"]),
        # the elbow bends back up (+A3) so no angle combination reaches below the floor
        g.transform(link2, (0, 0, L1), (A3, 0.0, 0.0)),
    ])
    turret = g.join([
        g.cylinder(0.13, 0.25, (0, 0, 0.175), M["robot"], vertices=32),
        g.box((0.24, 0.10, 0.12), (0, 0.0, 0.33), M["robot"]),        # shoulder bracket
        g.box((0.10, 0.08, 0.10), (0, 0.12, 0.20), M["metal"]),       # motor housing at the back
        g.transform(link1, (0, 0, 0.36), (-A2, 0.0, 0.0)),
    ])
    return [
        g.box((0.42, 0.42, 0.05), (0, 0, 0.025), M["metal"]),
        g.transform(turret, (0, 0, 0), (0.0, 0.0, A1)),
    ]


BUILDERS = {
    "Chair_1": chair_1, "Chair_2": chair_2, "Chair_3": chair_3, "Chair_4": chair_4,
    "Table_1": table_1, "Table_2": table_2, "Table_3": table_3, "Table_4": table_4,
    "Table_5": table_5, "Table_6": table_6, "Robot": robot,
}


def build_group(cls, mats) -> bpy.types.NodeTree:
    g = Graph(cls.node_group)
    params = {p.name: g.param(p.name, p.default, p.min, p.max, p.kind,
                              f"{p.name} ({'degrees' if p.unit == 'deg' else 'metres'}, "
                              f"{p.min:g} to {p.max:g})") for p in cls.params}
    try:
        builder = BUILDERS[cls.name]
    except KeyError:
        raise SystemExit(f"no shape defined for registry class {cls.name}: add it to BUILDERS")
    ng = g.output(g.join(builder(g, params, mats)))
    ng.description = cls.description
    ng["s2c_class"] = cls.name
    ng.asset_mark()
    ng.asset_data.catalog_id = CATALOG_IDS[cls.group]
    ng.asset_data.description = cls.description
    ng.asset_data.tags.new(cls.group)
    return ng


def write_catalogs(out_dir: str) -> None:
    lines = ["# This is an Asset Catalog Definition file for Blender.", "", "VERSION 1", ""]
    for key, path in CATALOGS.items():
        lines.append(f"{CATALOG_IDS[key]}:{path}:{path.replace('/', '-')}")
    with open(os.path.join(out_dir, "blender_assets.cats.txt"), "w") as fh:
        fh.write("\n".join(lines) + "\n")


def build_all(out_dir: str) -> list[str]:
    reg = load_registry()
    written = []
    for blend in sorted({c.blend for c in reg.classes}):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        mats = make_materials()
        groups = [build_group(c, mats) for c in reg.classes if c.blend == blend]
        path = os.path.join(out_dir, blend)
        ids = set(groups) | set(mats.values())
        bpy.data.libraries.write(path, ids, fake_user=True, compress=False)
        written.append(os.path.realpath(path))
    write_catalogs(out_dir)
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.dirname(load_registry().path))
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    for p in build_all(a.out):
        print("wrote", p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
