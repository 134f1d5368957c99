"""The files one run writes, checked before any work and replaced together or not at all.

A run declares its outputs first (``OutputSet.add``: the extension, a folder it can write, not a
folder or a device, not one of its inputs or a link to one, no two outputs at one path), writes
each to a temporary file beside it (``temp``), then ``commit`` renames every temporary file over
its final name with SIGINT and SIGTERM held back. A failed, cancelled or interrupted run removes
its temporary files (``discard``, or addon.interrupts at a signal) and leaves the previous files
exactly as they were; a killed one (SIGKILL) leaves at most a hidden ``.NAME.s2c-PID-*`` file that
the next run writing NAME removes.
"""
from __future__ import annotations

import os
import re
import signal
import uuid

from .errors import ScanToCADError

_TEMP = re.compile(r"^\.(?P<name>.+)\.s2c-(?P<pid>\d+)-[0-9a-f]{8}(?P<ext>\.[^.]+)$")
_HELD = (signal.SIGINT, signal.SIGTERM)
_live: list["OutputSet"] = []  # sets with temporary files not yet committed (for addon.interrupts)


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def remove_stale_temps(final: str) -> int:
    """Delete the temporary files of `final` left by runs that were killed (their process is gone)."""
    folder, name = os.path.split(final)
    removed = 0
    try:
        entries = os.listdir(folder)
    except OSError:
        return 0
    for entry in entries:
        m = _TEMP.match(entry)
        if m and m["name"] == name and not _pid_alive(int(m["pid"])):
            for path in (os.path.join(folder, entry), os.path.join(folder, entry) + "@"):
                try:
                    os.remove(path)
                    removed += 1
                except OSError:
                    pass
    return removed


def _same_file(a: str, b: str) -> bool:
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


class OutputSet:
    """The outputs of one run. Use as a context manager: leaving it by an exception discards
    the temporary files; ``commit()`` puts all outputs in place."""

    def __init__(self, inputs=()):
        self.inputs = [os.path.abspath(p) for p in inputs if p]
        self.finals: dict[str, str] = {}  # final path -> its temporary path
        self.omitted: set[str] = set()
        self.committed = False
        self._made_folders: list[str] = []

    # -------------------------------------------------------------- before the work

    def add(self, path: str, ext: str, what: str) -> str:
        """Check the output `path` (a `ext` file, e.g. ".blend") and reserve a temporary name for
        it; returns the absolute final path. ScanToCADError naming `what` when it cannot be written."""
        if not isinstance(path, str) or not path.strip():
            raise ScanToCADError(f"The {what} path is empty.")
        if "\0" in path:
            raise ScanToCADError(f"The {what} path contains a NUL character.")
        if not path.lower().endswith(ext):
            raise ScanToCADError(f"The {what} must be a {ext} file, got '{path}'.")
        final = os.path.abspath(path)
        if os.path.isdir(final):
            raise ScanToCADError(f"The {what} '{final}' is a folder, not a {ext} file.")
        if os.path.lexists(final) and not os.path.islink(final) and not os.path.isfile(final):
            raise ScanToCADError(f"The {what} '{final}' exists and is not a regular file.")
        for src in self.inputs:
            if _same_file(final, src):
                raise ScanToCADError(f"The {what} '{path}' is the input '{src}' (or a link to it); "
                                     "choose another output file.")
        for other in self.finals:
            if os.path.realpath(other) == os.path.realpath(final):
                raise ScanToCADError(f"The {what} '{path}' is also another output of this run.")
        folder = os.path.dirname(final)
        self._make_folder(folder, what)
        probe = os.path.join(folder, f".{os.path.basename(final)}.s2c-{os.getpid()}-{uuid.uuid4().hex[:8]}{ext}")
        try:
            fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            os.close(fd)
            os.remove(probe)
        except OSError as exc:
            raise ScanToCADError(f"Cannot write the {what} in '{folder}': {exc.strerror or exc}.") from exc
        remove_stale_temps(final)
        self.finals[final] = probe
        if self not in _live:
            _live.append(self)
        return final

    def _make_folder(self, folder: str, what: str) -> None:
        missing = []
        f = folder
        while f and not os.path.isdir(f):
            missing.append(f)
            parent = os.path.dirname(f)
            if parent == f:
                break
            f = parent
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as exc:
            raise ScanToCADError(f"Cannot create the folder '{folder}' for the {what}: "
                                 f"{exc.strerror or exc}.") from exc
        self._made_folders += missing

    # -------------------------------------------------------------- during the work

    def temp(self, final: str) -> str:
        """The temporary path to write `final` to (same folder and extension, hidden)."""
        try:
            return self.finals[os.path.abspath(final)]
        except KeyError:
            raise ValueError(f"'{final}' was not declared with OutputSet.add") from None

    def write_text(self, final: str, text: str) -> None:
        """Write a text output (UTF-8) to its temporary file, flushed to disk."""
        tmp = self.temp(final)
        try:
            with open(tmp, "w", encoding="utf-8") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            raise ScanToCADError(f"Cannot write '{final}': {exc.strerror or exc}.") from exc

    def omit(self, final: str) -> None:
        """This run has nothing to write to `final`: its previous file is removed at commit, so
        that no output of an older run stands beside this run's."""
        self.temp(final)
        self.omitted.add(os.path.abspath(final))

    # -------------------------------------------------------------- after the work

    def commit(self) -> list[str]:
        """Rename every temporary file over its final name (signals held back meanwhile); returns
        the final paths written. ScanToCADError when an output was not written."""
        missing = [f for f, t in self.finals.items() if f not in self.omitted and not os.path.isfile(t)]
        if missing:
            self.discard()
            raise ScanToCADError(f"Internal error: '{missing[0]}' was not written; no output was replaced.")
        for final, tmp in self.finals.items():
            if final not in self.omitted:
                _fsync(tmp)
        written = []
        held = hasattr(signal, "pthread_sigmask")
        if held:
            old = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD)
        try:
            for final, tmp in self.finals.items():
                if final in self.omitted:
                    if os.path.lexists(final):
                        os.remove(final)
                    continue
                os.replace(tmp, final)
                written.append(final)
            self.committed = True
            if self in _live:
                _live.remove(self)
        except OSError as exc:
            raise ScanToCADError(f"Cannot put the outputs in place: {exc.strerror or exc}.") from exc
        finally:
            if held:
                signal.pthread_sigmask(signal.SIG_SETMASK, old)
        for folder in {os.path.dirname(f) for f in written}:
            _fsync_dir(folder)
        return written

    def discard(self) -> None:
        """Remove the temporary files (and the folders this set created, when left empty)."""
        for tmp in self.finals.values():
            for path in (tmp, tmp + "@"):
                try:
                    os.remove(path)
                except OSError:
                    pass
        for folder in self._made_folders:  # deepest first
            try:
                os.rmdir(folder)
            except OSError:
                pass
        self._made_folders = []
        if self in _live:
            _live.remove(self)

    def __enter__(self) -> "OutputSet":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self.committed:
            self.discard()


def discard_live() -> bool:
    """Discard every uncommitted output set (called by addon.interrupts at a signal); True when
    one had been declared, so that no output was replaced."""
    had = bool(_live)
    for s in list(_live):
        s.discard()
    return had


def _fsync(path: str) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_dir(folder: str) -> None:
    if os.name == "nt":
        return
    _fsync(folder)
