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


# ---------------------------------------------------------------- import

def add_unit(p: argparse.ArgumentParser) -> None:
    from .addon.io_scan import UNITS

    p.add_argument("--unit", choices=list(UNITS), default="m",
                   help="length unit of the file's coordinates (default m); the scan is scaled to metres")


def add_import(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("import", help="import a scan (ply/pcd/xyz/pts/txt/las/laz/e57) and save a .blend")
    p.add_argument("scan", help="scan file")
    p.add_argument("-o", "--output", required=True, help="output .blend file")
    p.add_argument("--radius", type=float, default=0.005, help="point radius in metres (default 0.005)")
    add_unit(p)
    p.add_argument("--keep-scene", action="store_true",
                   help="add to the current Blender scene instead of an empty one (inside Blender)")
    return p


def cmd_import(args: argparse.Namespace) -> int:
    from .operators import files_job  # imports bpy

    res = files_job.import_to_blend(args.scan, args.output, radius=args.radius, unit=args.unit,
                                    keep_scene=args.keep_scene, progress=log_progress)
    obj = res.scan
    print(f"Imported {len(obj.data.vertices)} points into '{obj.name}'"
          f" (dropped {obj['s2c_invalid_dropped']} invalid); saved {res.written[0]}")
    return 0


# ---------------------------------------------------------------- reconstruct

def add_reconstruct(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from .addon.reconstruct.settings import knobs  # the declaration alone (no open3d)

    p = sub.add_parser("reconstruct", help="reconstruct a scan into fitted parametric templates "
                                           "(.blend, optional .glb, JSON report, preview image)")
    p.add_argument("scan", help="scan file (ply/pcd/xyz/pts/txt/las/laz/e57)")
    p.add_argument("-o", "--output", required=True, help="output .blend file")
    add_unit(p)
    p.add_argument("--glb", help="also write the fitted objects as binary glTF (scan's original coordinates)")
    p.add_argument("--report", help="also write the JSON report (docs/report.md, docs/report.schema.json)")
    p.add_argument("--render", help="also render a preview .png (Cycles, headless)")
    p.add_argument("--deviations-ply", metavar="PATH", help="also write the scan's points with their deviations "
                   "as a .ply with the scalar fields scalar_deviation and scalar_cluster (CloudCompare)")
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


def cmd_reconstruct(args: argparse.Namespace) -> int:
    from .addon.reconstruct.settings import ReconstructSettings, knobs, override_settings, setting_items

    settings = ReconstructSettings()
    for f in knobs():
        value = getattr(args, f.name, None) if f.metadata["cli"] else None
        if value is not None:
            setattr(settings, f.name, value)
    override_settings(settings, setting_items(args.setting))
    settings.validate()  # before anything is read or created
    from .operators import files_job, jobs  # imports bpy

    files = files_job.ReconstructFiles(blend=args.output, glb=args.glb, report=args.report, render=args.render,
                                       deviations=args.deviations_ply, render_size=tuple(args.render_size))
    res = files_job.reconstruct_to_files(args.scan, files, settings, model_paths=args.model_file, unit=args.unit,
                                         radius=args.radius, deviation_range=args.deviation_range,
                                         keep_scene=args.keep_scene, progress=log_progress)
    job, written = res.job, res.written
    if "render" in res.timings:
        print(f"Rendered the preview in {res.timings['render']:.1f} s")
    for w in res.warnings:
        print(f"warning: {w}", file=sys.stderr)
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
    p.add_argument("--resume", action="store_true",
                   help="keep the rooms of --out that stand whole with these arguments (made again otherwise)")
    add_engine(p, "1", "workers (default 1: in this process; more: worker processes, or Ray actors)")
    return p


def add_engine(p: argparse.ArgumentParser, workers: str | None, help_workers: str | None) -> None:
    """--engine / --address (and --workers) of the data generators (batch/shards.py, docs/batch.md)."""
    if workers is not None:
        p.add_argument("--workers", default=workers, metavar="W", help=help_workers)
    p.add_argument("--engine", default="local", metavar="local|ray",
                   help="local: this machine (default); ray: Ray actors, on a local Ray of --workers CPUs "
                        "started for this run or on the cluster at --address")
    p.add_argument("--address", default=None, metavar="ADDR", help="Ray cluster: auto or HEAD:PORT (--engine ray)")
    p.set_defaults(blender=False)  # loaded by the command where it runs here (not with Ray or worker processes)


def engine_options(args: argparse.Namespace, workers: int, own_local: bool):
    """The checked --engine / --address / --workers -> batch.shards.EngineOptions, or None where the
    generator runs here on its own (own_local: generate's process pool; else one worker: this process)."""
    if args.engine not in ("local", "ray"):
        raise ScanToCADError(f"--engine must be local or ray, got '{args.engine}'.")
    if args.address and args.engine != "ray":
        raise ScanToCADError("--address needs --engine ray.")
    if args.engine == "local" and (own_local or workers == 1):
        return None
    try:
        from .batch.shards import EngineOptions
    except ImportError:  # the Blender extension leaves batch/ out
        raise ScanToCADError(f"--engine {args.engine} with --workers {workers} needs the repository's batch "
                             "package: run python -m scan_to_cad from the repository (docs/batch.md).") from None
    return EngineOptions(engine=args.engine, workers=workers, address=args.address)


def cmd_rooms(args: argparse.Namespace) -> int:
    from .addon import rooms

    kwargs = dict(classes=args.classes, n_sensors=args.sensors, n_instances=args.objects,
                  sensor=args.sensor, max_points=args.max_points)
    rooms.check_room_args(**kwargs)  # bad arguments fail before Blender loads
    opt = engine_options(args, _whole("workers", args.workers, 1), own_local=False)
    from .addon import interrupts

    if opt is not None:
        from .batch import shards  # the workers load Blender, this process does not

        interrupts.raise_interrupts()  # the workers are stopped and their partial room files removed
        stats: dict = {}
        paths = shards.generate_rooms(opt, args.count, args.out, args.seed, progress=log_progress,
                                      resume=args.resume, stats=stats, **kwargs)
        if stats:
            print(f"Made on {stats['workers']} {opt.engine} worker(s); peak memory of one worker "
                  f"{stats.get('peak_memory_mb', 0)} MB")
    else:
        _import_blender()

        def factory():
            from .operators.templates import Evaluator  # imports bpy
            return Evaluator()

        interrupts.raise_interrupts()  # a room is written under temporary names, removed at a signal
        paths = rooms.generate_rooms(args.count, args.out, args.seed, evaluate_factory=factory,
                                     progress=log_progress, resume=args.resume, **kwargs)
    for p in paths:
        print(p)
    return 0


# ---------------------------------------------------------------- generate

GENERATE_MODES = ("as-scanned", "hpr", "full", "mixed", "fused")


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
                   help="worker processes (or Ray actors with --engine ray); 1 runs in this process (default 2)")
    add_engine(p, None, None)
    p.add_argument("--sensor", default="kinect", metavar="kinect|laser", help="virtual sensor (default kinect)")
    p.add_argument("--shard-size", default="256", metavar="M", help="samples per shard file (default 256)")
    p.add_argument("--overwrite", action="store_true", help="replace a data set already in --out")
    p.add_argument("--variation", default="0", metavar="SHARE",
                   help="share of chairs and tables varied beyond their template (arms, upholstery, swivel "
                        "bases, rails, things on them), labelled as the template (default 0)")
    p.add_argument("--realism", default="", metavar="LIST",
                   help="as-scanned frames with Kinect v1 effects: all, or any of quantise,flying,dropout")
    p.add_argument("--coords", default="template", metavar="template|camera",
                   help="camera: single frames in the camera's own axes (x right, y down, z forward)")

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
    import functools
    import time

    count = _whole("count", args.count, 1)
    seed = _whole("seed", args.seed, 0)
    points = _whole("points", args.points, 1)
    workers = _whole("workers", args.workers, 1)
    shard_size = _whole("shard-size", args.shard_size, 1)
    if args.mode not in GENERATE_MODES:
        raise ScanToCADError(f"--mode must be one of {', '.join(GENERATE_MODES)}, got '{args.mode}'.")
    try:
        variation = float(args.variation)
    except ValueError:
        raise ScanToCADError(f"--variation must be a number from 0 to 1, got '{args.variation}'.") from None
    realism = [r.strip() for r in args.realism.split(",") if r.strip()]
    if realism == ["all"]:
        from .addon.scanner import REALISM as realism
    opt = engine_options(args, workers, own_local=True)
    from .addon import interrupts

    kwargs = dict(classes=args.classes, count=count, seed=seed, mode=args.mode, n_points=points, sensor=args.sensor,
                  shard_size=shard_size, overwrite=args.overwrite, progress=log_progress, variation=variation,
                  realism=realism, coords=args.coords)
    if opt is not None:
        from .batch import shards  # the actors load Blender, this process does not

        stats: dict = {}
        run = functools.partial(shards.generate_dataset, opt, args.out, stats=stats, **kwargs)
    else:
        _import_blender()
        from .operators import jobs  # imports bpy

        run = functools.partial(jobs.generate_training_data, args.out, workers=workers, **kwargs)
    interrupts.raise_interrupts()  # the job deletes its shards and stops its workers itself
    t0 = time.perf_counter()
    try:
        manifest = run()
    except KeyboardInterrupt as exc:
        line, code = interrupts.message(exc)
        print(f"{line}; the shards written so far were deleted", file=sys.stderr)
        return code
    dt = time.perf_counter() - t0
    n = manifest["count"]
    if opt is None and not jobs.workers_can_start():
        workers = 1
    elif opt is not None:
        workers = stats.get("workers", workers)  # never more actors than shards
    print(f"Wrote {n} samples ({len(manifest['classes'])} classes x {count}, {args.mode}, {points} points,"
          f" {len(manifest['shards'])} shards) to {os.path.abspath(args.out)} in {dt:.1f} s"
          f" ({n / dt:.1f} samples/s with {workers} {'Ray ' if opt is not None else ''}"
          f"worker{'s' if workers > 1 else ''})")
    return 0


# ---------------------------------------------------------------- batch

def add_batch(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("batch", help="reconstruct many scans into OUT_DIR/<name>/ with an index (docs/batch.md)",
                       description="Reconstruct every scan of the INPUTs (files, folders searched recursively, "
                                   "globs) on a pool of workers that load Blender and the models once. Exit status "
                                   "0: all done; 1: any failed; 2: a usage error; 130/143: interrupted.")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="scan file, folder or glob")
    p.add_argument("-o", "--out-dir", required=True, help="output folder: <name>/<name>.blend/.json/..., index.*")
    p.add_argument("--workers", type=int, default=None,
                   help="workers (default: one per CPU here, or per --cpus-per-worker CPUs of the Ray cluster)")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local: worker processes here (default); ray: Ray actors")
    p.add_argument("--address", default=None,
                   help="Ray cluster: auto or HEAD:PORT (default: start a local Ray for this batch)")
    p.add_argument("--resume", action="store_true",
                   help="keep the scans done before with the same input bytes and settings")
    p.add_argument("--glb", action="store_true", help="also write <name>.glb (the fitted objects)")
    p.add_argument("--render", action="store_true", help="also render <name>.png (the contact sheet shows it)")
    p.add_argument("--render-size", type=int, nargs=2, default=(480, 360), metavar=("W", "H"),
                   help="preview size in pixels (default 480 360)")
    add_unit(p)
    p.add_argument("--setting", action="append", default=[], metavar="NAME=VALUE",
                   help="set a pipeline setting (as for reconstruct); repeatable")
    p.add_argument("--model-file", action="append", default=None, metavar="ONNX",
                   help="use this .onnx model (its .json beside it) instead of onnx/*.onnx; repeatable")
    p.add_argument("--cpus-per-worker", type=int, default=None,
                   help="CPUs (threads) per worker (default: this machine's CPUs / workers; 1 per Ray cluster worker)")
    p.add_argument("--worker-memory", type=float, default=None, metavar="GB",
                   help="memory declared per Ray worker (default: one worker's measured need, docs/batch.md)")
    p.set_defaults(blender=False)  # the parent never loads Blender; its workers do
    return p


def cmd_batch(args: argparse.Namespace) -> int:
    from .addon import interrupts
    from .addon.reconstruct.settings import setting_items
    from .batch.run import BatchOptions, run_batch

    for name in ("workers", "cpus_per_worker"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise ScanToCADError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}.")
    if args.address and args.engine != "ray":
        raise ScanToCADError("--address needs --engine ray.")
    if args.worker_memory is not None and not args.worker_memory > 0:
        raise ScanToCADError(f"--worker-memory must be a positive number of GB, got {args.worker_memory}.")
    opt = BatchOptions(inputs=args.inputs, out_dir=args.out_dir, workers=args.workers, engine=args.engine,
                       address=args.address, resume=args.resume, glb=args.glb, render=args.render,
                       render_size=tuple(args.render_size), unit=args.unit, settings=setting_items(args.setting),
                       model_files=args.model_file, cpus_per_worker=args.cpus_per_worker,
                       worker_memory=int(args.worker_memory * 1024 ** 3) if args.worker_memory else None)
    interrupts.raise_interrupts()  # the batch stops its workers and keeps its index itself
    try:
        return run_batch(opt)
    except KeyboardInterrupt as exc:
        line, code = interrupts.message(exc)
        print(f"{line}; the finished scans and the index in {os.path.abspath(args.out_dir)} are kept",
              file=sys.stderr)
        return code


# Other engineers: add (add_<name>, cmd_<name>) pairs here.
SUBCOMMANDS: list[tuple[Callable, Callable]] = [
    (add_import, cmd_import),
    (add_generate, cmd_generate),
    (add_rooms, cmd_rooms),
    (add_reconstruct, cmd_reconstruct),
    (add_batch, cmd_batch),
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
    if getattr(args, "blender", True):
        _import_blender()
    try:
        return int(args.func(args) or 0)
    except ScanToCADError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt as exc:  # the jobs that asked for it (interrupts.raise_interrupts)
        from .addon import interrupts

        line, code = interrupts.message(exc)
        print(line, file=sys.stderr)
        return code


def _import_blender() -> None:
    """Load Blender before any work: a signal during its start-up then exits cleanly (the handler
    of addon.interrupts), and Blender's own handlers, if it installs any, are replaced by ours."""
    from .addon import interrupts

    import bpy  # noqa: F401

    interrupts.reinstall()
