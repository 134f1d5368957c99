"""The one error type for problems the user can fix, the cancel signal, and the types of
the progress and cancel callbacks that long core functions take (docs/DESIGN.md)."""
from __future__ import annotations

from typing import Callable

#: progress(fraction 0..1, status text)
Progress = Callable[[float, str], None]
#: cancel() -> True to stop; the core then raises Cancelled
Cancel = Callable[[], bool]


class ScanToCADError(Exception):
    """A failure with a message written for the user (bad file, no model, nothing found)."""


class Cancelled(ScanToCADError):
    """The user cancelled a long-running job."""

    def __init__(self, message: str = "Cancelled by the user; nothing was changed."):
        super().__init__(message)
