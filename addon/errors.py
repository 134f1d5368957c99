"""The one error type for problems the user can fix, and the cancel signal."""


class ScanToCADError(Exception):
    """A failure with a message written for the user (bad file, no model, nothing found)."""


class Cancelled(ScanToCADError):
    """The user cancelled a long-running job."""

    def __init__(self, message: str = "Cancelled by the user; nothing was changed."):
        super().__init__(message)
