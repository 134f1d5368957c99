"""Command-line front end: ``python -m scan_to_cad <command> ...`` on the bpy module,
or inside Blender: ``blender -b --python-expr "import bl_ext.user_default.scan_to_cad.cli as c; c.main(['import', 'scan.ply', '-o', 'out.blend'])"``.

Each subcommand is one ``add_<name>(subparsers)`` + ``cmd_<name>(args) -> int``
pair listed in SUBCOMMANDS; the command functions call the job functions in
operators/jobs.py. User errors (ScanToCADError) print one line to stderr and
exit with code 2, without a traceback.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Callable, Sequence

from .addon.errors import ScanToCADError

EXIT_USER_ERROR = 2


def log_progress(fraction: float, text: str) -> None:
    """Progress callback for batch mode: one log line per step."""
    print(f"[{fraction * 100:5.1f}%] {text}", flush=True)


def reset_blender() -> None:
    """Start from an empty scene (factory settings, no user preferences)."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)


def save_blend(path: str) -> str:
    import bpy

    from .addon.io_scan import check_output_path

    path = check_output_path(path, ".blend", "output")
    result = bpy.ops.wm.save_as_mainfile(filepath=path, check_existing=False)
    if "FINISHED" not in result:
        raise ScanToCADError(f"Blender could not save '{path}'.")
    return path


# ---------------------------------------------------------------- import

def add_unit(p: argparse.ArgumentParser) -> None:
    from .addon.io_scan import UNITS

    p.add_argument("--unit", choices=list(UNITS), default="m",
                   help="length unit of the file's coordinates (default m); the scan is scaled to metres")


def add_import(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("import", help="import a scan (ply/pcd/xyz/pts/txt/las/laz) and save a .blend")
    p.add_argument("scan", help="scan file")
    p.add_argument("-o", "--output", required=True, help="output .blend file")
    p.add_argument("--radius", type=float, default=0.005, help="point radius in metres (default 0.005)")
    add_unit(p)
    p.add_argument("--keep-scene", action="store_true",
                   help="add to the current Blender scene instead of an empty one (inside Blender)")
    return p


def cmd_import(args: argparse.Namespace) -> int:
    if not args.output.lower().endswith(".blend"):
        raise ScanToCADError(f"Output must be a .blend file, got '{args.output}'.")
    from .operators import jobs  # imports bpy

    if not args.keep_scene:
        reset_blender()
    obj = jobs.import_scan(args.scan, progress=log_progress, radius=args.radius, unit=args.unit)
    out = save_blend(args.output)
    print(f"Imported {len(obj.data.vertices)} points into '{obj.name}'"
          f" (dropped {obj['s2c_invalid_dropped']} invalid); saved {out}")
    return 0


# ---------------------------------------------------------------- reconstruct

def add_reconstruct(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from .addon.reconstruct.settings import knobs  # the declaration alone (no open3d)

    p = sub.add_parser("reconstruct", help="reconstruct a scan into fitted parametric templates "
                                           "(.blend, optional .glb, JSON report, preview image)")
    p.add_argument("scan", help="scan file (ply/pcd/xyz/pts/txt/las/laz)")
    p.add_argument("-o", "--output", required=True, help="output .blend file")
    add_unit(p)
    p.add_argument("--glb", help="also write the fitted objects as binary glTF (scan's original coordinates)")
    p.add_argument("--report", help="also write the JSON report (schema in README.md)")
    p.add_argument("--render", help="also render a preview .png (Cycles, headless)")
    p.add_argument("--model-file", action="append", default=None, metavar="ONNX",
                   help="use this .onnx model (with its .json beside it) instead of onnx/*.onnx; repeatable")
    # The settings with a flag of their own (ReconstructSettings metadata); None = the default.
    for f in knobs():
        m = f.metadata
        if not m["cli"]:
            continue
        if m["kind"] is bool:
            p.add_argument(m["cli"], dest=f.name, action="store_const", const=not f.default, default=None,
                           help=f"{m['label'].lower()} {'off' if f.default else 'on'}: {m['doc'].lower()}")
            continue
        choices = [o[0] for o in m["options"]] or None
        unit = " m" if m["unit"] == "m" else ""
        p.add_argument(m["cli"], dest=f.name, type=m["kind"], default=None, choices=choices,
                       help=f"{m['doc']} (default {f.default}{unit})")
    p.add_argument("--setting", action="append", default=[], metavar="NAME=VALUE",
                   help="set any other pipeline setting (addon/reconstruct/settings.py ReconstructSettings, "
                        "docs/tuning.md); repeatable")
    p.add_argument("--deviation-range", type=float, default=0.05,
                   help="deviation in metres shown red in the colour map (default 0.05)")
    p.add_argument("--radius", type=float, default=0.005, help="point radius in metres (default 0.005)")
    p.add_argument("--render-size", type=int, nargs=2, default=(960, 720), metavar=("W", "H"),
                   help="preview size in pixels (default 960 720)")
    p.add_argument("--keep-scene", action="store_true",
                   help="add to the current Blender scene instead of an empty one (inside Blender)")
    return p


def _check_out(path: str | None, ext: str, what: str) -> None:
    if path is not None and not path.lower().endswith(ext):
        raise ScanToCADError(f"{what} must be a {ext} file, got '{path}'.")


def cmd_reconstruct(args: argparse.Namespace) -> int:
    import json
    import time

    from .addon.reconstruct.settings import ReconstructSettings, knobs, override_settings, setting_items

    _check_out(args.output, ".blend", "Output")
    _check_out(args.glb, ".glb", "--glb")
    _check_out(args.report, ".json", "--report")
    _check_out(args.render, ".png", "--render")
    settings = ReconstructSettings()
    for f in knobs():
        value = getattr(args, f.name, None) if f.metadata["cli"] else None
        if value is not None:
            setattr(settings, f.name, value)
    override_settings(settings, setting_items(args.setting))
    settings.validate()  # before anything is read or created
    from .operators import export, jobs, properties  # imports bpy

    models = jobs.find_models(settings.model, args.model_file)  # fails fast when no model is installed
    if not args.keep_scene:
        reset_blender()
    properties.ensure_properties()  # the results list is saved in the .blend
    t0 = time.perf_counter()
    scan = jobs.import_scan(args.scan, progress=log_progress, radius=args.radius, unit=args.unit)
    t_import = time.perf_counter() - t0
    job = jobs.reconstruct_scene(scan, settings, models=models, progress=log_progress,
                                 deviation_range=args.deviation_range)
    job.timings["import"] = t_import
    out = save_blend(args.output)
    written = [out]
    if args.glb:
        if job.objects:
            written.append(export.export_glb(args.glb, job.objects, scan))
        else:
            print("warning: no objects were fitted; no .glb written", file=sys.stderr)
    if args.report:
        path = os.path.abspath(args.report)
        try:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "w", encoding="utf-8") as fh:
                json.dump(jobs.report_dict(job, scan), fh, indent=1, allow_nan=False)
        except OSError as exc:
            raise ScanToCADError(f"Cannot write the report '{path}': {exc.strerror or exc}.") from exc
        written.append(path)
    if args.render:
        t = time.perf_counter()
        written.append(export.render_preview(args.render, scan, job.objects, resolution=tuple(args.render_size)))
        print(f"Rendered the preview in {time.perf_counter() - t:.1f} s")
    r = job.result
    stages = ", ".join(f"{k} {v:.2f}" for k, v in {**job.timings, **r.timings}.items())
    print(f"{jobs.summary(job)}; stages (s): {stages}")
    for fo in r.objects:
        how = "" if fo.named_by_network else \
            f"  (chosen by its fit over the network's {fo.network_class}: fitness {fo.fitness:.2f})"
        print(f"  {fo.class_name:10s} conf {fo.confidence:.2f}  at ({fo.position[0]:+.2f}, {fo.position[1]:+.2f},"
              f" {fo.position[2]:+.2f})  yaw {fo.yaw_deg:6.1f}  mean dev {fo.mean_dev * 100:.2f} cm{how}")
    for c in r.unidentified:
        why = f" ({c.reason})" if c.reason else ""
        print(f"  unidentified: {c.n_points} points, best guess {c.best_class} at {c.best_confidence:.2f}{why}")
    for m in r.messages:
        print(f"  note: {m}")
    print("Wrote " + ", ".join(written))
    return 0


# ---------------------------------------------------------------- rooms

def add_rooms(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("rooms", help="generate labelled synthetic rooms: scan .ply + ground-truth .json + .labels.npy")
    p.add_argument("--count", type=int, default=1, help="number of rooms (default 1)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=100000,
                   help="seed of the first room; room k gets seed+k (rooms use seeds >= 100000; default 100000)")
    p.add_argument("--classes", default="furniture",
                   help="furniture | robot | all | a group | comma-separated class names (default furniture)")
    p.add_argument("--sensors", type=int, default=None, help="sensor positions per room, 1-5 (default random)")
    p.add_argument("--objects", type=int, default=None, help="template instances per room, 1-10 (default random)")
    p.add_argument("--sensor", default="kinect", help="kinect | laser (default kinect)")
    p.add_argument("--max-points", type=int, default=None, help="cap on points per room (default 2000000)")
    return p


def cmd_rooms(args: argparse.Namespace) -> int:
    from .addon import rooms

    kwargs = dict(classes=args.classes, n_sensors=args.sensors, n_instances=args.objects,
                  sensor=args.sensor, max_points=args.max_points)
    rooms.check_room_args(**kwargs)  # bad arguments fail before Blender loads

    def factory():
        from .operators.templates import Evaluator  # imports bpy
        return Evaluator()

    paths = rooms.generate_rooms(args.count, args.out, args.seed, evaluate_factory=factory,
                                 progress=log_progress, **kwargs)
    for p in paths:
        print(p)
    return 0


# ---------------------------------------------------------------- generate

GENERATE_MODES = ("as-scanned", "hpr", "full", "mixed")


def add_generate(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "generate", help="generate a labelled object training data set (shard_*.npz + manifest.json)",
        description="Labelled object point clouds from the templates: random parameters, the template "
                    "evaluated in Blender, then scanned by virtual depth sensors (as-scanned), hidden point "
                    "removal (hpr), the whole surface (full) or 40%% as-scanned / 60%% full (mixed).")
    p.add_argument("--classes", default="all",
                   help="all | furniture | robot | a group (chairs, tables) | comma-separated class names "
                        "(default all)")
    p.add_argument("--count", required=True, metavar="N", help="samples per class")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (must not hold a data set yet)")
    p.add_argument("--seed", default="0", metavar="S", help="seed; same seed, same bytes (default 0)")
    p.add_argument("--mode", default="mixed", metavar="|".join(GENERATE_MODES),
                   help="sampling mode (default mixed)")
    p.add_argument("--points", default="4096", metavar="P", help="points per sample (default 4096)")
    p.add_argument("--workers", default="2", metavar="W",
                   help="worker processes; 1 runs in this process (default 2)")
    p.add_argument("--sensor", default="kinect", metavar="kinect|laser", help="virtual sensor (default kinect)")
    p.add_argument("--shard-size", default="256", metavar="M", help="samples per shard file (default 256)")
    p.add_argument("--overwrite", action="store_true", help="replace a data set already in --out")

    def one_line_error(message: str):  # a missing option, say: one line, exit 2
        print(f"error: generate: {message} (see python -m scan_to_cad generate --help)", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)

    p.error = one_line_error
    return p


def _whole(name: str, text: str, low: int) -> int:
    try:
        value = int(str(text).strip())
    except ValueError:
        raise ScanToCADError(f"--{name} must be a whole number, got '{text}'.") from None
    if value < low:
        raise ScanToCADError(f"--{name} must be at least {low}, got {value}.")
    return value


def cmd_generate(args: argparse.Namespace) -> int:
    import time

    count = _whole("count", args.count, 1)
    seed = _whole("seed", args.seed, 0)
    points = _whole("points", args.points, 1)
    workers = _whole("workers", args.workers, 1)
    shard_size = _whole("shard-size", args.shard_size, 1)
    if args.mode not in GENERATE_MODES:
        raise ScanToCADError(f"--mode must be one of {', '.join(GENERATE_MODES)}, got '{args.mode}'.")
    from .operators import jobs  # imports bpy

    t0 = time.perf_counter()
    try:
        manifest = jobs.generate_training_data(
            args.out, classes=args.classes, count=count, seed=seed, mode=args.mode, n_points=points,
            sensor=args.sensor, workers=workers, shard_size=shard_size, overwrite=args.overwrite,
            progress=log_progress)
    except KeyboardInterrupt:
        print("error: interrupted; the shards written so far were deleted", file=sys.stderr)
        return 130
    dt = time.perf_counter() - t0
    n = manifest["count"]
    if not jobs.workers_can_start():
        workers = 1
    print(f"Wrote {n} samples ({len(manifest['classes'])} classes x {count}, {args.mode}, {points} points,"
          f" {len(manifest['shards'])} shards) to {os.path.abspath(args.out)} in {dt:.1f} s"
          f" ({n / dt:.1f} samples/s with {workers} worker{'s' if workers > 1 else ''})")
    return 0


# Other engineers: add (add_<name>, cmd_<name>) pairs here.
SUBCOMMANDS: list[tuple[Callable, Callable]] = [
    (add_import, cmd_import),
    (add_generate, cmd_generate),
    (add_rooms, cmd_rooms),
    (add_reconstruct, cmd_reconstruct),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m scan_to_cad",
                                     description="Scan to CAD: scans to parametric CAD in Blender.")
    sub = parser.add_subparsers(dest="command", required=True)
    for add, cmd in SUBCOMMANDS:
        add(sub).set_defaults(func=cmd)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one subcommand; returns the exit code (0 ok, 2 user error)."""
    if argv is None:
        argv = sys.argv[1:]
        # Inside Blender, arguments after "--" are ours.
        if "--" in sys.argv:
            argv = sys.argv[sys.argv.index("--") + 1:]
    args = build_parser().parse_args(list(argv))
    try:
        return int(args.func(args) or 0)
    except ScanToCADError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
