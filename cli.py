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

    path = os.path.abspath(path)
    folder = os.path.dirname(path)
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise ScanToCADError(f"Cannot create folder '{folder}': {exc.strerror or exc}.") from exc
    if not os.access(folder, os.W_OK):
        raise ScanToCADError(f"Cannot write to folder '{folder}'.")
    result = bpy.ops.wm.save_as_mainfile(filepath=path, check_existing=False)
    if "FINISHED" not in result:
        raise ScanToCADError(f"Blender could not save '{path}'.")
    return path


# ---------------------------------------------------------------- import

def add_import(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("import", help="import a scan (ply/pcd/xyz/pts/txt/las/laz) and save a .blend")
    p.add_argument("scan", help="scan file")
    p.add_argument("-o", "--output", required=True, help="output .blend file")
    p.add_argument("--radius", type=float, default=0.005, help="point radius in metres (default 0.005)")
    p.add_argument("--keep-scene", action="store_true",
                   help="add to the current Blender scene instead of an empty one (inside Blender)")
    return p


def cmd_import(args: argparse.Namespace) -> int:
    if not args.output.lower().endswith(".blend"):
        raise ScanToCADError(f"Output must be a .blend file, got '{args.output}'.")
    from .operators import jobs  # imports bpy

    if not args.keep_scene:
        reset_blender()
    obj = jobs.import_scan(args.scan, progress=log_progress, radius=args.radius)
    out = save_blend(args.output)
    print(f"Imported {len(obj.data.vertices)} points into '{obj.name}'"
          f" (dropped {obj['s2c_invalid_dropped']} invalid); saved {out}")
    return 0


# Other engineers: add (add_<name>, cmd_<name>) pairs here.
SUBCOMMANDS: list[tuple[Callable, Callable]] = [
    (add_import, cmd_import),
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
