"""The one error type a user sees: a one-line message, exit code 2, no traceback."""

from __future__ import annotations

from pathlib import Path


class BevbuildError(Exception):
    """Bad input or a missing prerequisite. The CLI prints `error: <message>` and exits 2."""

    def __init__(self, message: str, path: str | Path | None = None):
        if path is None and message.startswith("Caught ") and "\nOriginal Traceback" in message:
            # torch's DataLoader re-raises a worker's error as this type with the worker's
            # traceback as its message: keep the one line the worker raised
            message = message.rstrip().rsplit("\n", 1)[-1].split("BevbuildError: ", 1)[-1]
        self.path = None if path is None else Path(path)
        self.message = message
        super().__init__(f"{path}: {message}" if path is not None else message)
