"""Ctrl-C and SIGTERM on the command line: one line on stderr and exit 130 / 143, at any moment.

``python -m scan_to_cad`` calls install() before anything else, Blender included. The handler
then exits at once (os._exit): unwinding an exception through Blender's start-up is what crashed
or got swallowed, and nothing needs unwinding because every output is written under a temporary
name (addon.outputs) that the handler removes first, so the previous outputs stay as they were.
Jobs that clean up after themselves (generate, rooms: their worker pools and shards) call
raise_interrupts(): a signal then raises KeyboardInterrupt (Terminated for SIGTERM) into them.
"""
from __future__ import annotations

import os
import signal

EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}
_NAMES = {signal.SIGINT: "interrupted (Ctrl-C)", signal.SIGTERM: "terminated (SIGTERM)"}
_mode: str | None = None  # None: not installed; "exit" or "raise"


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C into jobs that clean up after themselves."""


def _exit_now(signum, frame) -> None:
    from . import outputs

    kept = outputs.discard_live()
    tail = "; no output was replaced" if kept else ""
    try:
        os.write(2, f"error: {_NAMES.get(signum, f'signal {signum}')}{tail}\n".encode())
    finally:
        os._exit(EXIT_CODES.get(signum, 128 + int(signum)))


def _raise(signum, frame) -> None:
    raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def _set(handler) -> None:
    for sig in EXIT_CODES:
        if signal.getsignal(sig) is not signal.SIG_IGN:  # a background job of a script ignores Ctrl-C: keep it so
            signal.signal(sig, handler)


def install() -> None:
    """Exit cleanly at SIGINT / SIGTERM from now on (main thread only)."""
    global _mode
    _mode = "exit"
    _set(_exit_now)


def raise_interrupts() -> None:
    """Let SIGINT / SIGTERM raise KeyboardInterrupt / Terminated instead (when installed)."""
    global _mode
    if _mode is not None:
        _mode = "raise"
        _set(_raise)


def reinstall() -> None:
    """Put our handlers back after a library (Blender) may have replaced them."""
    if _mode == "exit":
        _set(_exit_now)
    elif _mode == "raise":
        _set(_raise)


def ignore() -> None:
    """Ignore SIGINT / SIGTERM from now on (when installed): for the shutdown after the command,
    during which Python would otherwise restore the default action (killed by the signal)."""
    if _mode is not None:
        _set(signal.SIG_IGN)


def installed() -> bool:
    return _mode is not None


def message(exc: BaseException) -> tuple[str, int]:
    """The one line and exit code for an interrupt that reached the command's top level."""
    sig = signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT
    return f"error: {_NAMES[sig]}", EXIT_CODES[sig]
