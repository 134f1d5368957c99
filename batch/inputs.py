"""The scans of a batch: INPUT arguments (files, folders searched recursively, globs) -> Scan."""
from __future__ import annotations

import glob
import hashlib
import os
from dataclasses import dataclass

from ..addon.errors import ScanToCADError
from ..addon.io_scan import SUPPORTED_EXTENSIONS

HASH_BLOCK = 1 << 20  # bytes read at a time for the sha256


@dataclass
class Scan:
    name: str        # OUT_DIR/<name>/<name>.*
    path: str        # absolute
    size: int        # bytes
    sha256: str
    error: str = ""  # why it could not be read (its row fails without a worker)


def _in_folder(folder: str) -> list[str]:
    """The scan files under `folder` (readers' extensions, hidden files and folders left out), sorted."""
    found = []
    for root, dirs, files in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for f in sorted(files):
            if not f.startswith(".") and os.path.splitext(f)[1].lower() in SUPPORTED_EXTENSIONS:
                found.append(os.path.join(root, f))
    return found


def collect_paths(inputs: list[str]) -> list[str]:
    """Absolute scan paths, in argument order, each file once. A named file is taken whatever its
    extension (the reader's message then fails its row); ScanToCADError for an input that is none."""
    paths: list[str] = []
    for item in inputs:
        if os.path.isdir(item):
            found = _in_folder(item)
        elif os.path.isfile(item):
            found = [item]
        elif glob.has_magic(item):
            found = []
            for m in sorted(glob.glob(item, recursive=True)):
                found += _in_folder(m) if os.path.isdir(m) else [m] if os.path.isfile(m) else []
            if not found:
                raise ScanToCADError(f"No scan matches '{item}'.")
        else:
            raise ScanToCADError(f"No such scan file or folder: '{item}'.")
        paths += [os.path.abspath(p) for p in found]
    seen, unique = set(), []
    for p in paths:
        key = os.path.realpath(p)
        if key not in seen:
            seen.add(key)
            unique.append(p)
    if not unique:
        raise ScanToCADError(f"No scans found in {', '.join(repr(i) for i in inputs)} "
                             f"(looked for {', '.join(SUPPORTED_EXTENSIONS)}).")
    return unique


def scan_names(paths: list[str]) -> list[str]:
    """One output name per path: the file's stem, or stem-<8 hex of its path> where stems collide."""
    stems = [os.path.splitext(os.path.basename(p))[0] or "scan" for p in paths]
    lower = [s.lower() for s in stems]
    return [s if lower.count(s.lower()) == 1 else f"{s}-{hashlib.sha1(p.encode()).hexdigest()[:8]}"
            for s, p in zip(stems, paths)]


def file_sha256(path: str) -> tuple[int, str]:
    """(size in bytes, sha256 hex) of a file; ScanToCADError when it cannot be read."""
    h = hashlib.sha256()
    size = 0
    try:
        with open(path, "rb") as fh:
            while block := fh.read(HASH_BLOCK):
                h.update(block)
                size += len(block)
    except OSError as exc:
        raise ScanToCADError(f"Cannot read the scan '{path}': {exc.strerror or exc}.") from exc
    return size, h.hexdigest()


def collect_scans(inputs: list[str]) -> list[Scan]:
    """The batch's scans with their names, sizes and hashes."""
    paths = collect_paths(inputs)
    scans = []
    for n, p in zip(scan_names(paths), paths):
        try:
            scans.append(Scan(n, p, *file_sha256(p)))
        except ScanToCADError as exc:
            scans.append(Scan(n, p, 0, "", str(exc)))
    return scans
