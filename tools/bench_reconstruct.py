"""Reconstruction benchmark (issue 6 acceptance): quality on synthetic rooms, the robot
digital twin, speed, and the real scans.

    .venv/bin/python tools/bench_reconstruct.py [--rooms 20] [--quick] [--no-write]
        [--furniture-model onnx/furniture.onnx] [--robot-model onnx/robot.onnx]

Runs on the bpy module (.venv): templates are evaluated through
operators.templates.Evaluator, rooms come from addon.rooms (seeds 200000..299999, never
used in training: object training data uses seeds below 200000, and the parameter
stage's room clouds (training.room_clusters) rooms 300000.. and up).

(a) Rooms: every room through reconstruct() with the shipped furniture model.
    A truth instance is detected when a fitted object's origin (footprint centre on
    the floor) lies within 20 cm (horizontal) of the truth's; one-to-one matching.
    Recall = matched / truth instances, precision = matched / fitted objects, class
    accuracy over matched pairs, yaw error modulo 360/yaw_symmetry (round classes
    skipped), Erm as in training/metrics.py (|p - p_true| / max(|p_true|, 10% of the
    largest |bound|), mean over a class's parameters, then over classes) over matched
    pairs of the right class, after refinement and before it (the estimate of the network
    and its detail stages).
(b) Robot rooms (classes="robot"): angle errors A1-A4 (deg), A1 modulo the base's
    symmetry as the yaw is (TURNS_WITH_BASE).
(c) Speed: a 1,000,000-point room with 8 objects end to end (the median of
    --speed-repeats runs), per-stage split, and the growth 100k -> 1M -> 5M points
    (subsets / jittered copies of one room's points).
(d) The real scans in ../shared/realdata: what is found, and docs/real_<name>.png.
(e) Hold-out: 20 more rooms (seeds 250000..) drawn the same way as (a), never used to
    choose a change (the tuning rooms 240000.. are), to show how far (a)'s figures carry over.
(f) A second hold-out (seeds 290000..), the same way: (e)'s figures had been looked at
    after several changes, so (f) is the set no decision has seen.
Writes docs/results.md between <!-- bench_reconstruct:start/end --> (unless --no-write).
"""
from __future__ import annotations

import argparse
import glob
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

import numpy as np

from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.inference import load_model
from scan_to_cad.addon.metrics import relative_floor
from scan_to_cad.addon.reconstruct import ReconstructSettings, reconstruct
from scan_to_cad.addon.registry import load_registry
from scan_to_cad.tools.results_doc import machine_info, speed_note, update_section

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

REALDATA = os.path.join(os.path.dirname(ROOT), "shared", "realdata")
DOCS = os.path.join(ROOT, "docs")
ROOM_SEED = 200000       # accuracy rooms: 200000 + i
HOLDOUT_SEED = 250000    # (e) hold-out rooms, never used to choose a change
HOLDOUT2_SEED = 290000   # (f) a second hold-out, first measured 2026-12-15 (after (e) had been seen 6 times)
TUNING_SEEDS = (240000, 260000, 270000, 280000)  # 20 rooms each, for trying changes on (not reported here)
ROBOT_SEED = 210000      # robot rooms
SPEED_SEED = 220000      # the speed room
MATCH_RADIUS = 0.20      # m, horizontal
TARGETS = {"recall": 0.95, "precision": 0.95, "class_accuracy": 0.95, "yaw_deg": 10.0, "Erm": 0.03,
           "speed_s": 10.0}


def log(*a):
    print(*a, flush=True)


def cpu_load() -> str:
    """The machine's load while measuring (other processes share the 2 cores)."""
    try:
        la = os.getloadavg()
    except OSError:
        return "unknown"
    return f"load average {la[0]:.2f} / {la[1]:.2f} (1 / 5 min) on {os.cpu_count()} cores, {speed_note()}"


# ---------------------------------------------------------------- models
def default_model(name: str) -> str | None:
    path = os.path.join(ROOT, "onnx", f"{name}.onnx")
    return path if os.path.isfile(path) else None


def load_models(args, registry):
    out, notes = {}, []
    furn = args.furniture_model or default_model("furniture")
    if furn is None:
        furn = os.path.join(ROOT, "tests", "data", "tiny_furniture.onnx")
        notes.append("onnx/furniture.onnx is not there: the tiny test fixture "
                     "tests/data/tiny_furniture.onnx was used (a weak model)")
    out["furniture"] = load_model(furn, registry)
    robot = args.robot_model or default_model("robot")
    if robot is not None:
        out["robot"] = load_model(robot, registry)
    else:
        notes.append("no robot model (onnx/robot.onnx) was available: the robot part was skipped")
    return out, {"furniture": furn, "robot": robot}, notes


# ---------------------------------------------------------------- rooms
def make_room(seed, ev, registry, **kw):
    from scan_to_cad.addon import rooms
    return rooms.make_room(seed, ev, registry=registry, **kw)


# ---------------------------------------------------------------- matching and metrics
def yaw_of(matrix: np.ndarray) -> float:
    """Yaw (deg) of the template's x axis in a z-up scan frame."""
    return math.degrees(math.atan2(matrix[1, 0], matrix[0, 0]))


def yaw_error(a_deg: float, b_deg: float, symmetry: int) -> float | None:
    if symmetry == 0:
        return None
    period = 360.0 / symmetry
    d = (a_deg - b_deg) % period
    return min(d, period - d)


#: Parameters that turn a template's upper part about the vertical axis relative to its
#: base: with a base of yaw_symmetry k the placement knows the base's frame only modulo
#: 360/k degrees, and such a turn with it (the robot's A1 = 87 deg in one frame is the same
#: pose as 3 deg in the frame a quarter turn on), so its error is taken modulo 360/k, as the
#: yaw's is.
TURNS_WITH_BASE = {"Robot": ("A1",)}


def parameter_errors(tc, estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """|estimate - truth| per parameter, raw units; TURNS_WITH_BASE ones modulo the base's period."""
    estimate = np.asarray(estimate, np.float64)
    err = np.abs(estimate - truth)
    if tc.yaw_symmetry > 0:
        for name in TURNS_WITH_BASE.get(tc.name, ()):
            k = tc.param_names.index(name)
            err[k] = yaw_error(float(estimate[k]), float(truth[k]), tc.yaw_symmetry)
    return err


def match(objects, instances, radius=MATCH_RADIUS) -> list[tuple[int, int]]:
    """One-to-one (object index, instance index) pairs within `radius` (xy)."""
    from scipy.optimize import linear_sum_assignment

    if not objects or not instances:
        return []
    P = np.array([o.position[:2] for o in objects])
    T = np.array([np.asarray(i.position)[:2] for i in instances])
    D = np.linalg.norm(P[:, None] - T[None], axis=2)
    r, c = linear_sum_assignment(np.where(D < radius, D, 1e6))
    return [(int(i), int(j)) for i, j in zip(r, c) if D[i, j] < radius]


@dataclass
class Pair:
    truth_class: str
    pred_class: str
    yaw_err: float | None
    dist: float
    rel_after: np.ndarray | None     # (k,) relative errors, right class only
    rel_before: np.ndarray | None
    abs_after: np.ndarray | None     # (k,) raw units
    abs_before: np.ndarray | None
    mean_dev: float
    mean_dev_before: float
    refined: bool
    confidence: float


def evaluate_room(res, room, registry) -> dict:
    pairs = []
    for oi, ii in match(res.objects, room.instances):
        o, inst = res.objects[oi], room.instances[ii]
        tc = registry.get(inst.class_name)
        ye = yaw_error(yaw_of(o.matrix), float(inst.yaw_deg), tc.yaw_symmetry)
        rel_a = rel_b = abs_a = abs_b = None
        if o.class_name == inst.class_name:
            truth = np.asarray(inst.params, dtype=np.float64)
            after, before = tc.as_vector(o.params), tc.as_vector(o.network_params)
            fl = np.maximum(np.abs(truth), relative_floor(tc))
            abs_a, abs_b = parameter_errors(tc, after, truth), parameter_errors(tc, before, truth)
            rel_a, rel_b = abs_a / fl, abs_b / fl
        pairs.append(Pair(inst.class_name, o.class_name, ye,
                          float(np.linalg.norm(o.position[:2] - np.asarray(inst.position)[:2])),
                          rel_a, rel_b, abs_a, abs_b, o.mean_dev, o.mean_dev_before_refine,
                          o.refined, o.confidence))
    # Segmentation alone: truth instances with any cluster (fitted or not) within the radius.
    centres = [o.position[:2] for o in res.objects] + [c.center[:2] for c in res.unidentified]
    seen = 0
    for inst in room.instances:
        if centres and np.min(np.linalg.norm(np.array(centres) - np.asarray(inst.position)[:2], axis=1)) < MATCH_RADIUS:
            seen += 1
    matched_truth = {ii for _, ii in match(res.objects, room.instances)}
    missed = [room.instances[i].class_name for i in range(len(room.instances)) if i not in matched_truth]
    matched_obj = {oi for oi, _ in match(res.objects, room.instances)}
    false_pos = [res.objects[i].class_name for i in range(len(res.objects)) if i not in matched_obj]
    return {"pairs": pairs, "n_truth": len(room.instances), "n_objects": len(res.objects),
            "n_unidentified": len(res.unidentified), "segmented": seen, "missed": missed,
            "false_positives": false_pos}


def summarise(evals: list[dict], registry) -> dict:
    pairs = [p for e in evals for p in e["pairs"]]
    n_truth = sum(e["n_truth"] for e in evals)
    n_obj = sum(e["n_objects"] for e in evals)
    yaw = [p.yaw_err for p in pairs if p.yaw_err is not None and p.truth_class == p.pred_class]
    per_class_after, per_class_before = {}, {}
    for p in pairs:
        if p.rel_after is not None:
            per_class_after.setdefault(p.truth_class, []).append(p.rel_after)
            per_class_before.setdefault(p.truth_class, []).append(p.rel_before)

    def erm(d):
        if not d:
            return float("nan")
        return float(np.mean([np.mean(np.stack(v), axis=0).mean() for v in d.values()]))

    confusion = {}
    for p in pairs:
        if p.truth_class != p.pred_class:
            key = f"{p.truth_class}->{p.pred_class}"
            confusion[key] = confusion.get(key, 0) + 1
    return {
        "rooms": len(evals), "truth": n_truth, "objects": n_obj, "matched": len(pairs),
        "recall": len(pairs) / max(n_truth, 1), "precision": len(pairs) / max(n_obj, 1),
        "segmented": sum(e["segmented"] for e in evals) / max(n_truth, 1),
        "class_accuracy": float(np.mean([p.truth_class == p.pred_class for p in pairs])) if pairs else float("nan"),
        "yaw_mean": float(np.mean(yaw)) if yaw else float("nan"),
        "yaw_median": float(np.median(yaw)) if yaw else float("nan"),
        "yaw_within_10": float(np.mean(np.array(yaw) <= 10.0)) if yaw else float("nan"),
        "yaw_max": float(np.max(yaw)) if yaw else float("nan"),
        "Erm_after": erm(per_class_after), "Erm_before": erm(per_class_before),
        "Erm_per_class": {c: [float(np.mean(np.stack(per_class_before[c]))),
                              float(np.mean(np.stack(v)))] for c, v in sorted(per_class_after.items())},
        "mean_dev": float(np.mean([p.mean_dev for p in pairs])) if pairs else float("nan"),
        "mean_dev_before": float(np.mean([p.mean_dev_before for p in pairs])) if pairs else float("nan"),
        "refined_share": float(np.mean([p.refined for p in pairs])) if pairs else float("nan"),
        "centre_error": float(np.mean([p.dist for p in pairs])) if pairs else float("nan"),
        "missed": sorted(c for e in evals for c in e["missed"]),
        "false_positives": sorted(c for e in evals for c in e["false_positives"]),
        "confusions": confusion,
    }


# ---------------------------------------------------------------- (a) rooms
def bench_rooms(ev, models, registry, n_rooms, seed0, settings, classes="furniture") -> dict:
    evals, times, npts, per_room = [], [], [], []
    for i in range(n_rooms):
        seed = seed0 + i
        t0 = time.perf_counter()
        room = make_room(seed, ev, registry, classes=classes)
        t_gen = time.perf_counter() - t0
        res = reconstruct(room.points, models, ev, settings, registry=registry)
        e = evaluate_room(res, room, registry)
        evals.append(e)
        times.append(res.timings["total"])
        npts.append(len(room.points))
        ok = sum(p.truth_class == p.pred_class for p in e["pairs"])
        per_room.append({"seed": seed, "points": len(room.points), "truth": e["n_truth"],
                         "objects": e["n_objects"], "matched": len(e["pairs"]), "right_class": ok,
                         "unidentified": e["n_unidentified"], "time_s": res.timings["total"]})
        log(f"  room {seed}: {len(room.points):>8d} pts (gen {t_gen:4.1f} s), truth {e['n_truth']}, "
            f"fitted {e['n_objects']}, matched {len(e['pairs'])}, right class {ok}, "
            f"unidentified {e['n_unidentified']}, missed {e['missed']}, false {e['false_positives']}, "
            f"{res.timings['total']:.1f} s")
        for p in e["pairs"]:
            extra = "" if p.rel_after is None else \
                f" Er {p.rel_before.mean():.3f}->{p.rel_after.mean():.3f}"
            ye = "-" if p.yaw_err is None else f"{p.yaw_err:5.1f}"
            log(f"      {p.truth_class:8s} as {p.pred_class:8s} conf {p.confidence:.2f} d {p.dist * 100:4.1f} cm "
                f"yaw {ye} dev {p.mean_dev_before * 1000:5.1f}->{p.mean_dev * 1000:5.1f} mm{extra}")
    s = summarise(evals, registry)
    s.update(time_mean=float(np.mean(times)), points_mean=float(np.mean(npts)), per_room=per_room,
             evals=evals)
    return s


# ---------------------------------------------------------------- (b) robot
def bench_robot(ev, models, registry, n_rooms, settings) -> dict:
    s = bench_rooms(ev, {"robot": models["robot"]}, registry, n_rooms, ROBOT_SEED, settings, classes="robot")
    names = registry.get("Robot").param_names
    after = [p.abs_after for e in s["evals"] for p in e["pairs"] if p.abs_after is not None]
    before = [p.abs_before for e in s["evals"] for p in e["pairs"] if p.abs_before is not None]
    s["angles_after"] = dict(zip(names, np.mean(after, axis=0).tolist())) if after else {}
    s["angles_before"] = dict(zip(names, np.mean(before, axis=0).tolist())) if before else {}
    s["angles_max_after"] = dict(zip(names, np.max(after, axis=0).tolist())) if after else {}
    return s


# ---------------------------------------------------------------- (c) speed
def resize_cloud(points: np.ndarray, n: int, rng) -> np.ndarray:
    """n points from a cloud: a random subset, or jittered copies (1 mm) when n is larger."""
    if n <= len(points):
        return points[np.sort(rng.choice(len(points), n, replace=False))]
    reps = int(math.ceil(n / len(points)))
    out = np.concatenate([points] + [points + rng.normal(0, 0.001, points.shape).astype(points.dtype)
                                     for _ in range(reps - 1)])
    return out[:n]


def blender_job():
    """operators.jobs.reconstruct_scene when the Blender side exists, else None."""
    try:
        from scan_to_cad.operators import jobs
    except Exception:  # noqa: BLE001 - a half-finished module elsewhere must not stop the bench
        return None
    return getattr(jobs, "reconstruct_scene", None)


def peak_rss_gb() -> float:
    """The process's peak resident memory so far (GB): after the sizes in rising order, each
    row's figure bounds that size's own peak (the process holds the room and the models too)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2  # Linux: KiB


def bench_speed(ev, models, registry, settings, sizes, repeats: int = 3) -> dict:
    """Core time per size; at 1M points also the end-to-end Blender job, `repeats` times
    (this machine's timings spread by 10-20% from run to run): the median is reported
    and judged, with every run's time."""
    import bpy
    from scan_to_cad.addon.io_scan import write_ply
    from scan_to_cad.operators import jobs

    room = make_room(SPEED_SEED, ev, registry, n_instances=8, n_sensors=5)
    rng = np.random.default_rng(0)
    log(f"  speed room {SPEED_SEED}: {len(room.points)} points, {len(room.instances)} instances")
    out = {"room_points": len(room.points), "instances": len(room.instances), "sizes": []}
    job = blender_job()
    out["blender_job"] = job is not None
    for n in sizes:
        pts = resize_cloud(room.points, n, rng)
        res = reconstruct(pts, models, ev, settings, registry=registry)
        row = {"n": n, "core": dict(res.timings), "objects": len(res.objects),
               "unidentified": len(res.unidentified), "peak_rss_gb": peak_rss_gb()}
        if n == 1_000_000:
            # The same points through a PLY file, imported and reconstructed in Blender.
            with tempfile.TemporaryDirectory() as tmp:
                ply = os.path.join(tmp, "speed.ply")
                rows = np.sort(rng.choice(len(room.points), n, replace=n > len(room.points)))
                write_ply(ply, pts, room.colors[rows].astype(np.float32) / 255.0)
                runs = []
                for _ in range(max(1, repeats) if job is not None else 1):
                    ev.close()  # its hidden scene goes with the reset; it starts a new one on its next call
                    bpy.ops.wm.read_factory_settings(use_empty=True)
                    t0 = time.perf_counter()
                    obj = jobs.import_scan(ply)
                    run = {"import_s": time.perf_counter() - t0}
                    if job is not None:
                        t0 = time.perf_counter()
                        job_out = job(obj, settings, models=models)
                        run["blender_s"] = time.perf_counter() - t0
                        run["end_to_end_s"] = run["import_s"] + run["blender_s"]
                        timings = getattr(job_out, "timings", None) or (job_out.get("timings") if isinstance(job_out, dict) else None)
                        if timings:
                            run["blender_timings"] = dict(timings)
                        if getattr(job_out, "result", None) is not None:
                            run["job_core"] = dict(job_out.result.timings)
                    runs.append(run)
                # The median run (by end-to-end time) stands for the size; every run is kept.
                runs_sorted = sorted(runs, key=lambda r: r.get("end_to_end_s", r["import_s"]))
                row.update(runs_sorted[len(runs_sorted) // 2])
                row["end_to_end_runs_s"] = [r["end_to_end_s"] for r in runs if "end_to_end_s" in r]
        log(f"  {n:>9d} points: core {res.timings['total']:.2f} s "
            + " ".join(f"{k} {v:.2f}" for k, v in res.timings.items() if k != "total")
            + (f"; import {row['import_s']:.2f} s" if "import_s" in row else "")
            + (f"; Blender job {row['blender_s']:.2f} s (" + " ".join(
                f"{k} {v:.2f}" for k, v in {**row.get("blender_timings", {}),
                                           "core": row.get("job_core", {}).get("total", float("nan"))}.items())
               + f"), end to end {row['end_to_end_s']:.2f} s (median of "
               + ", ".join(f"{v:.2f}" for v in row["end_to_end_runs_s"]) + ")" if "blender_s" in row else "")
            + f"; {row['objects']} objects, {row['unidentified']} unidentified")
        out["sizes"].append(row)
    return out


# ---------------------------------------------------------------- (d) real scans
def cli_has_reconstruct() -> bool:
    try:
        from scan_to_cad import cli
    except Exception:  # noqa: BLE001
        return False
    return any(getattr(add, "__name__", "") == "add_reconstruct" for add, _ in getattr(cli, "SUBCOMMANDS", []))


def render_fallback(scan, res, registry, out_png: str, ev=None) -> None:
    """A small Workbench render of the scan's points (grey, fitted points coloured by
    deviation) and the fitted templates, in the levelled frame, camera framing all."""
    import bpy
    from mathutils import Matrix

    from scan_to_cad.addon.colormap import deviation_colors
    from scan_to_cad.operators import bridge
    from scan_to_cad.operators.templates import instantiate

    if ev is not None:
        ev.close()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    up = Matrix(res.up.tolist())
    pts = scan.points
    step = max(1, len(pts) // 300000)
    idx = np.arange(0, len(pts), step)
    dev = res.point_deviations()[idx]
    lab = res.point_labels()[idx]
    cols = np.full((len(idx), 3), 0.55, np.float32)
    if scan.colors is not None:
        cols = 0.35 + 0.4 * np.asarray(scan.colors, np.float32)[idx]
    cols[lab <= -2] = (0.85, 0.55, 0.1)   # unidentified clusters: orange
    fit = np.isfinite(dev)
    cols[fit] = deviation_colors(dev[fit], 0.05)
    obj = bridge.points_to_object("scan", pts[idx], cols, radius=0.006)
    obj.matrix_world = up
    coll = bpy.data.collections.new("CAD")
    scene.collection.children.link(coll)
    for o in res.objects:
        t = instantiate(o.class_name, registry.get(o.class_name).as_vector(o.params), coll)
        t.matrix_world = up @ Matrix(o.matrix.tolist())
        t.color = (0.8, 0.8, 0.85, 0.55)
    lev = pts @ res.up_rotation.T + res.up_translation
    lo, hi = np.percentile(lev, 1, axis=0), np.percentile(lev, 99, axis=0)
    lo[2] = max(lo[2], -0.1)
    centre, radius = 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo)
    cam_data = bpy.data.cameras.new("cam")
    cam = bpy.data.objects.new("cam", cam_data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    direction = np.array([0.55, -0.75, 0.65])
    direction /= np.linalg.norm(direction)
    cam.location = centre + direction * radius * 2.2
    from mathutils import Vector
    cam.rotation_euler = (Vector(centre.tolist()) - cam.location).to_track_quat("-Z", "Y").to_euler()
    cam_data.lens = 35
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "STUDIO"
    scene.display.shading.color_type = "ATTRIBUTE"
    scene.display.shading.show_cavity = False
    scene.render.resolution_x, scene.render.resolution_y = 960, 720
    scene.render.filepath = os.path.abspath(out_png)
    bpy.ops.render.render(write_still=True)


def bench_real(ev, models, registry, settings, paths=None) -> list[dict]:
    from scan_to_cad.addon.io_scan import read_scan

    rows = []
    files = sorted(glob.glob(os.path.join(REALDATA, "*.pcd")) + glob.glob(os.path.join(REALDATA, "*.ply")))
    use_cli = cli_has_reconstruct()
    for path in files:
        name = os.path.splitext(os.path.basename(path))[0]
        row = {"name": name, "file": os.path.basename(path)}
        try:
            scan = read_scan(path)
            res = reconstruct(scan.points, models, ev, settings, registry=registry)
            row.update(points=scan.n_points, floor=res.floor_found, time_s=res.timings["total"],
                       objects=[(o.class_name, o.confidence, o.mean_dev, o.n_points) for o in res.objects],
                       unidentified=[(c.best_class, c.best_confidence, c.n_points,
                                      [round(float(v), 2) for v in c.size],
                                      c.reason + (f" {c.fit_share:.0%} within 5 cm" if math.isfinite(c.fit_share) else ""))
                                     for c in res.unidentified],
                       messages=res.messages)
            png = os.path.join(DOCS, f"real_{name}.png")
            if use_cli:
                with tempfile.TemporaryDirectory() as tmp:
                    cmd = [sys.executable, "-m", "scan_to_cad", "reconstruct", path, "-o",
                           os.path.join(tmp, "r.blend"), "--render", png]
                    for mp in (paths or {}).values():
                        if mp:
                            cmd += ["--model-file", mp]
                    p = subprocess.run(cmd, capture_output=True, text=True)
                    row["render"] = "CLI reconstruct --render" if p.returncode == 0 else \
                        f"CLI failed ({p.returncode}): {p.stderr.strip()[-300:]}"
                    if p.returncode != 0:
                        render_fallback(scan, res, registry, png, ev)
            else:
                render_fallback(scan, res, registry, png, ev)
                row["render"] = "bench's own Workbench render (no CLI reconstruct yet)"
            row["png"] = os.path.relpath(png, ROOT)
        except Exception as exc:  # noqa: BLE001 - report, do not hide
            row["error"] = f"{type(exc).__name__}: {exc}"
        log(f"  {name}: " + json.dumps({k: v for k, v in row.items() if k != "name"}, default=str))
        rows.append(row)
    return rows


# ---------------------------------------------------------------- report
def fmt(v, d=3):
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{d}f}"


def model_note(path) -> str:
    """The model file and what its metadata says about its training."""
    if not path:
        return "none"
    rel = path if not path.startswith(ROOT) else os.path.relpath(path, ROOT)
    try:
        with open(os.path.splitext(path)[0] + ".json", encoding="utf-8") as fh:
            tr = json.load(fh).get("training") or {}
        vm = tr.get("val_metrics") or {}
        return (f"`{rel}` ({tr.get('kind', '?')}, {tr.get('epochs_done', '?')} epochs, validation accuracy "
                f"{vm.get('accuracy', float('nan')):.3f}, Erm {vm.get('Erm', float('nan')):.3f})")
    except (OSError, ValueError, TypeError):
        return f"`{rel}`"


def mark(ok: bool) -> str:
    return "met" if ok else "**missed**"


def rooms_table(a: dict, heading: str, seed0: int) -> list[str]:
    """Markdown lines of one room set's results (parts a and e)."""
    return [heading + f" (seeds {seed0}..{seed0 + a['rooms'] - 1}, "
            f"mean {a['points_mean'] / 1e3:.0f}k points, {a['truth']} furniture instances)", "",
            "| metric | value | target |", "|---|---|---|",
            f"| detection recall (fitted object within 20 cm) | {fmt(a['recall'])} ({a['matched']}/{a['truth']}) | >= 0.95, {mark(a['recall'] >= 0.95)} |",
            f"| detection precision | {fmt(a['precision'])} ({a['matched']}/{a['objects']}) | >= 0.95, {mark(a['precision'] >= 0.95)} |",
            f"| segmentation (any cluster within 20 cm) | {fmt(a['segmented'])} | - |",
            f"| class accuracy (matched) | {fmt(a['class_accuracy'])} | >= 0.95, {mark(a['class_accuracy'] >= 0.95)} |",
            f"| yaw error mean / median / max (deg, mod symmetry) | {fmt(a['yaw_mean'], 1)} / {fmt(a['yaw_median'], 1)} / {fmt(a['yaw_max'], 1)} | mean <= 10, {mark(a['yaw_mean'] <= 10)} |",
            f"| share of yaw errors <= 10 deg | {fmt(a['yaw_within_10'])} | - |",
            f"| Erm after refinement | {fmt(a['Erm_after'], 4)} | <= 0.03, {mark(a['Erm_after'] <= 0.03)} |",
            f"| Erm before refinement (network + detail stages) | {fmt(a['Erm_before'], 4)} | - |",
            f"| mean deviation before -> after refinement (mm) | {fmt(a['mean_dev_before'] * 1000, 2)} -> {fmt(a['mean_dev'] * 1000, 2)} | - |",
            f"| refinement kept (share of objects) | {fmt(a['refined_share'], 2)} | - |",
            f"| centre error of matched objects (cm) | {fmt(a['centre_error'] * 100, 1)} | - |",
            f"| mean reconstruct() time per room (s) | {fmt(a['time_mean'], 1)} | - |", "",
            f"Missed instances: {', '.join(a['missed']) or 'none'}. False positives (fitted, no truth within 20 cm): "
            f"{', '.join(a['false_positives']) or 'none'}. Confusions: "
            f"{', '.join(f'{k} x{v}' for k, v in a['confusions'].items()) or 'none'}.", "",
            "Erm per class (before -> after refinement): " + ", ".join(
                f"{k} {v[0]:.3f} -> {v[1]:.3f}" for k, v in a["Erm_per_class"].items()) + ".", ""]


def markdown(args, paths, notes, a, b, c, d, settings, cmd, started, load_before, load_after, e=None,
             f=None) -> str:
    L = ["## Reconstruction (issue 6): quality, robot, speed, real scans", "",
         f"`{cmd}` — run {started} UTC on {machine_info()}; {load_before} at the start, {load_after} "
         "at the end (training runs shared the cores while the load is above 2: timings are then pessimistic).", "",
         f"Models: furniture {model_note(paths['furniture'])}, robot "
         f"{model_note(paths['robot'])}; rooms (a) and speed (c) with "
         f"{'the furniture model alone (--furniture-only)' if args.furniture_only else 'every model given, as the default model auto does'}"
         f". Settings: defaults of "
         f"ReconstructSettings (voxel {settings.voxel_size} m, DBSCAN eps {settings.cluster_eps} m, "
         f"confidence >= {settings.confidence_threshold}, {settings.icp_yaw_starts} ICP yaw starts, refinement "
         f"{'on' if settings.refine else 'off'} with {settings.refine_evaluations} evaluations).", ""]
    for n in notes:
        L.append(f"- Note: {n}")
    if notes:
        L.append("")
    if a:
        L += rooms_table(a, f"### (a) {a['rooms']} synthetic rooms", ROOM_SEED)
    if e:
        L += rooms_table(e, f"### (e) Hold-out: {e['rooms']} more synthetic rooms, not used to choose any change", HOLDOUT_SEED)
        L += ["The rooms of (a) have been the development benchmark since the first reconstruction session "
              "(changes were checked on them), so their figures may flatter the pipeline. These rooms are drawn "
              f"the same way from seeds {HOLDOUT_SEED}.. and are not used to choose any change or setting (that is "
              f"what the tuning rooms, seeds {', '.join(f'{t}..' for t in TUNING_SEEDS)}, are for): they show how far "
              "(a) carries over.", ""]
    if f:
        L += rooms_table(f, f"### (f) Second hold-out: {f['rooms']} more synthetic rooms", HOLDOUT2_SEED)
        L += [f"Drawn the same way from seeds {HOLDOUT2_SEED}.. and first measured on 2026-12-15, after the "
              "hold-out (e) had been looked at several times (its aggregate figures, and which classes its false "
              "positives were): (f) is the set that no decision has seen.", ""]
    if b:
        L += [f"### (b) Robot digital twin: {b['rooms']} robot rooms (seeds {ROBOT_SEED}..)", "",
              f"Detected {b['matched']}/{b['truth']} robots (precision {fmt(b['precision'])}); yaw error mean "
              f"{fmt(b['yaw_mean'], 1)} deg (mod 90, the base's symmetry). A1, the turret's turn on the "
              "base, is compared modulo 90 deg too (TURNS_WITH_BASE: 87 deg in one of the base's frames is "
              "the same pose as 3 deg in the next).", "",
              "| angle | mean abs error before refinement (deg) | after refinement (deg) | max after (deg) |", "|---|---|---|---|"]
        for k in b.get("angles_after", {}):
            L.append(f"| {k} | {b['angles_before'][k]:.2f} | {b['angles_after'][k]:.2f} | {b['angles_max_after'][k]:.2f} |")
        L.append("")
    if c:
        L += [f"### (c) Speed (room seed {SPEED_SEED}, {c['instances']} objects, {c['room_points']} points "
              "scanned; other sizes are random subsets or 1 mm-jittered copies of it)", "",
              "| points | core total (s) | preprocess | floor | planes | cluster | identify | place | refine | deviations | import PLY -> Blender (s) | Blender job (s) | end to end (s) | process peak memory so far (GB) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in c["sizes"]:
            t = r["core"]
            L.append(f"| {r['n']:,} | {t['total']:.2f} | " + " | ".join(
                f"{t.get(k, 0.0):.2f}" for k in ("preprocess", "floor", "planes", "cluster", "identify", "place",
                                                 "refine", "deviations"))
                + f" | {fmt(r.get('import_s'), 2)} | {fmt(r.get('blender_s'), 2)} | {fmt(r.get('end_to_end_s'), 2)}"
                + f" | {fmt(r.get('peak_rss_gb'), 2)} |")
        ten = next((r for r in c["sizes"] if r["n"] == 10_000_000), None)
        if ten is not None:
            L += ["", f"10M points, core: {ten['core']['total']:.2f} s, target <= 40 s (issue 28): "
                      f"{mark(ten['core']['total'] <= 40)}; process peak memory {ten['peak_rss_gb']:.2f} GB, "
                      f"target <= 6 GB: {mark(ten['peak_rss_gb'] <= 6)}."]
        one = next((r for r in c["sizes"] if r["n"] == 1_000_000), None)
        if one is not None:
            if "end_to_end_s" in one:
                bt = one.get("blender_timings", {})
                jc = one.get("job_core", {})
                L += ["", f"1M points end to end through the Blender job (operators/jobs.import_scan of the PLY, then "
                          f"jobs.reconstruct_scene: reading the points from the object, the core, creating the "
                          f"template objects + deviation attributes + colour map): {one['end_to_end_s']:.2f} s "
                          f"(import {one['import_s']:.2f} s, " + ", ".join(f"{k} {v:.2f} s" for k, v in bt.items())
                          + f", core {jc.get('total', float('nan')):.2f} s: " + ", ".join(
                              f"{k} {v:.2f}" for k, v in jc.items() if k != "total")
                          + f"); target <= 10 s (issue 6): {mark(one['end_to_end_s'] <= 10)}; "
                          f"<= 5 s (issue 28): {mark(one['end_to_end_s'] <= 5)}."]
                runs = one.get("end_to_end_runs_s", [])
                if len(runs) > 1:
                    L += ["", f"That is the median of {len(runs)} runs of the job in a row "
                              f"({', '.join(f'{v:.2f}' for v in runs)} s; min {min(runs):.2f}, max {max(runs):.2f} s), "
                              "the table row and split are the median run's."]
            else:
                tot = one["core"]["total"] + one.get("import_s", 0.0)
                L += ["", f"operators/jobs.reconstruct_scene does not exist yet, so the Blender object creation and "
                          f"colour map are not measured: PLY import + core = {tot:.2f} s "
                          f"(target <= 10 s end to end: {mark(tot <= 10)} for the measured part)."]
        L.append("")
    if d:
        L += ["### (d) Real scans (../shared/realdata)", ""]
        for r in d:
            if "error" in r:
                L.append(f"- `{r['file']}`: **error** {r['error']}")
                continue
            objs = "; ".join(f"{cl} (conf {cf:.2f}, mean dev {dv * 1000:.1f} mm, {n} pts)" for cl, cf, dv, n in r["objects"]) or "none"
            unid = "; ".join(f"{cl or '?'} {cf:.2f} ({n} pts, {s[0]}x{s[1]}x{s[2]} m, {why})"
                             for cl, cf, n, s, why in r["unidentified"]) or "none"
            L.append(f"- `{r['file']}` ({r['points']:,} points, floor {'found' if r['floor'] else 'NOT found'}, "
                     f"{r['time_s']:.1f} s): fitted: {objs}. Unidentified clusters (best guess, confidence): {unid}. "
                     f"Picture: `{r.get('png', '-')}` ({r.get('render', '')}).")
        L.append("")
        for r in d:
            if "png" in r:
                L.append(f"![{r['name']}]({os.path.relpath(os.path.join(ROOT, r['png']), DOCS)})")
        L.append("")
    return "\n".join(L)


PART_ORDER = "aefbcd"  # the order of the parts in results.md


def split_parts(section: str) -> tuple[str, dict]:
    """(text before the first part, {letter: markdown block}) of a bench_reconstruct section."""
    import re

    blocks = re.split(r"(?m)^(?=### \()", section)
    head, out = "", {}
    for b in blocks:
        hit = re.match(r"### \(([abcdef])\)", b)
        if hit:
            out[hit.group(1)] = b
        elif not out:
            head += b
    return head, out


def previous_parts(letters) -> dict:
    """{letter: markdown block} of the parts `letters` in the current results.md section,
    so a partial run (e.g. --parts c on a quiet machine) keeps the others."""
    import re

    from scan_to_cad.tools.results_doc import read_section
    section = read_section("bench_reconstruct")
    if section is None:
        return {}
    _, blocks = split_parts(section)
    return {k: re.sub(r"\n\(Part \([abcdef]\) above is from the previous.*?\)\n", "\n", b, flags=re.S)
            for k, b in blocks.items() if k in letters}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rooms", type=int, default=20)
    ap.add_argument("--robot-rooms", type=int, default=None, help="default: 10 (--quick: 2)")
    ap.add_argument("--quick", action="store_true", help="4 rooms, 2 robot rooms, speed 100k and 1M only")
    ap.add_argument("--furniture-model")
    ap.add_argument("--robot-model")
    ap.add_argument("--parts", default="abcdef", help="which parts to run (letters of a, b, c, d, e, f)")
    ap.add_argument("--no-write", action="store_true", help="print only, leave docs/ alone")
    ap.add_argument("--sizes", default=None, help="(c): point counts, comma-separated (default 100000,1000000,5000000)")
    ap.add_argument("--speed-repeats", type=int, default=3,
                    help="(c): runs of the 1M end-to-end job; the median is reported (default 3)")
    ap.add_argument("--furniture-only", action="store_true",
                    help="rooms (a) and speed (c) with the furniture model alone; by default every model "
                         "is given, as the add-on's default (model 'auto') does")
    ap.add_argument("--setting", action="append", default=[], metavar="NAME=VALUE",
                    help="override a ReconstructSettings field (JSON value), e.g. candidate_probability=0.01")
    args = ap.parse_args(argv)
    n_rooms = 4 if args.quick and args.rooms == 20 else args.rooms
    n_robot = args.robot_rooms if args.robot_rooms is not None else (2 if args.quick else 10)
    sizes = [int(v) for v in args.sizes.split(",")] if args.sizes else \
        [100_000, 1_000_000] if args.quick else [100_000, 1_000_000, 5_000_000]
    started = time.strftime("%Y-%m-%d %H:%M", time.gmtime())
    load_before = cpu_load()
    cmd = "python tools/bench_reconstruct.py " + " ".join(argv if argv is not None else sys.argv[1:])
    registry = load_registry()
    models, paths, notes = load_models(args, registry)
    settings = ReconstructSettings()
    if args.setting:
        from scan_to_cad.operators import jobs  # the CLI's --setting parsing and type checks

        try:
            jobs.override_settings(settings, jobs.setting_items(args.setting))
            settings.validate()
        except ScanToCADError as exc:
            ap.error(str(exc))
    log(f"bench_reconstruct: {started} UTC, {machine_info()}, {load_before}")
    log(f"models: {paths}")
    for n in notes:
        log("note:", n)
    from scan_to_cad.operators.templates import Evaluator

    a = b = c = d = e = f = None
    room_models = {"furniture": models["furniture"]} if args.furniture_only else models
    with Evaluator(registry) as ev:
        if "a" in args.parts:
            log(f"(a) {n_rooms} furniture rooms")
            a = bench_rooms(ev, room_models, registry, n_rooms, ROOM_SEED, settings)
            log(json.dumps({k: v for k, v in a.items() if k not in ("per_room", "evals")}, indent=1, default=str))
        if "e" in args.parts:
            log(f"(e) {n_rooms} hold-out furniture rooms")
            e = bench_rooms(ev, room_models, registry, n_rooms, HOLDOUT_SEED, settings)
            log(json.dumps({k: v for k, v in e.items() if k not in ("per_room", "evals")}, indent=1, default=str))
        if "f" in args.parts:
            log(f"(f) {n_rooms} second hold-out furniture rooms")
            f = bench_rooms(ev, room_models, registry, n_rooms, HOLDOUT2_SEED, settings)
            log(json.dumps({k: v for k, v in f.items() if k not in ("per_room", "evals")}, indent=1, default=str))
        if "b" in args.parts and "robot" in models:
            log(f"(b) {n_robot} robot rooms")
            b = bench_robot(ev, models, registry, n_robot, settings)
            log(json.dumps({k: v for k, v in b.items() if k not in ("per_room", "evals")}, indent=1, default=str))
        if "c" in args.parts:
            log("(c) speed")
            c = bench_speed(ev, room_models, registry, settings, sizes, args.speed_repeats)
        if "d" in args.parts:
            log("(d) real scans")
            if os.path.isdir(REALDATA):
                d = bench_real(ev, models, registry, settings, paths)
            else:
                notes.append(f"{REALDATA} is absent: real scans skipped")
    load_after = cpu_load()
    md = markdown(args, paths, notes, a, b, c, d, settings, cmd, started, load_before, load_after, e, f)
    kept = previous_parts(set("abcdef") - {k for k, v in zip("abcdef", (a, b, c, d, e, f)) if v})
    if kept:  # the parts this run did not repeat, from the previous run, in their place
        head, blocks = split_parts(md)
        for k, block in kept.items():
            blocks[k] = (f"{block.rstrip()}\n\n(Part ({k}) above is from the previous full run; this run "
                         f"did not repeat it.)\n\n")
        md = head + "".join(blocks[k].rstrip() + "\n\n" for k in PART_ORDER if k in blocks)
    log("\n" + md)
    if not args.no_write:
        update_section("bench_reconstruct", md)
        log("wrote docs/results.md (section bench_reconstruct)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
