"""The one error type a user sees: a one-line message, exit code 2, no traceback."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pydantic import ValidationError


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


# What pydantic puts before the message of an error a validator raised.
PYDANTIC_PREFIXES = ("Value error, ", "Assertion failed, ")


def pydantic_message(msg: str) -> str:
    """A pydantic error message as a clause of ours: no `Value error, `, lower-case first."""
    for prefix in PYDANTIC_PREFIXES:
        msg = msg.removeprefix(prefix)
    return msg[:1].lower() + msg[1:]


def validation_error(
    exc: ValidationError,
    source: str | Path,
    *,
    missing: str = "is required",
    document: str | None = None,
    suggest: Callable[[tuple], str] = lambda loc: "",
    hint: str = "",
) -> BevbuildError:
    """The first error of a pydantic validation of the file `source` as one line naming its
    key (`key 'a.b': reason (got X)`), then `hint` and the count of the other errors.

    `missing` follows a missing key's name, `document` replaces the line when the whole file
    is wrong (not an object), and `suggest(loc)` follows an unknown key (`did you mean`)."""
    errors = exc.errors()
    err = errors[0]
    key = ".".join(str(p) for p in err["loc"])
    if not key and document is not None:
        line = document
    elif err["type"] == "extra_forbidden":
        line = f"unknown key '{key or '<top>'}'" + suggest(err["loc"])
    elif err["type"] == "missing":
        line = f"key '{key or '<top>'}' {missing}"
    else:
        got = err.get("input")
        got_s = f" (got {got!r})" if not isinstance(got, dict | list) else ""
        line = f"key '{key or '<top>'}': {pydantic_message(err['msg'])}{got_s}"
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return BevbuildError(line + hint + more, source)
