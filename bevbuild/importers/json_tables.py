"""A JSON table (a file holding one array of objects, as nuScenes ships its database) read one
row at a time, so a table of millions of rows never sits in memory whole.

`table_rows(path)` yields the objects in file order; a caller keeps only the rows and fields it
needs. A file that is not an array of objects is a one-line error naming it and the row.
"""

from __future__ import annotations

import codecs
import json
from collections.abc import Iterator
from pathlib import Path

from ..errors import BevbuildError

CHUNK_BYTES = 1 << 20
# A row is at most this long: a parse error further than this from the end of what has been
# read is the file's fault, not the chunk's end.
MAX_ROW_CHARS = 1 << 16
_SPACE = " \t\r\n"


def table_rows(path: str | Path, chunk_bytes: int = CHUNK_BYTES) -> Iterator[dict]:
    """The objects of the JSON array in `path`, one at a time."""
    path = Path(path)
    if not path.is_file():
        raise BevbuildError("missing table", path)
    decoder = json.JSONDecoder()
    text = codecs.getincrementaldecoder("utf-8")()
    buf, pos, eof, row = "", 0, False, 0
    with open(path, "rb") as f:

        def more() -> bool:
            """Read the next chunk into `buf` (dropping what was consumed); False at the end."""
            nonlocal buf, pos, eof
            if eof:
                return False
            data = f.read(chunk_bytes)
            try:
                fresh = text.decode(data, final=not data)
            except UnicodeDecodeError as exc:
                raise BevbuildError(f"not UTF-8 text ({exc.reason})", path) from None
            buf, pos = buf[pos:] + fresh, 0
            eof = not data
            return True

        def skip_space() -> str:
            """The next non-space character ('' at the end of the file), not consumed."""
            nonlocal pos
            while True:
                while pos < len(buf) and buf[pos] in _SPACE:
                    pos += 1
                if pos < len(buf):
                    return buf[pos]
                if not more():
                    return ""

        if skip_space() != "[":
            raise BevbuildError("not a JSON table (an array of objects)", path)
        pos += 1
        if skip_space() == "]":
            return
        while True:
            try:
                value, end = decoder.raw_decode(buf, pos)
            except json.JSONDecodeError as exc:
                if exc.pos < len(buf) - MAX_ROW_CHARS or not more():
                    raise BevbuildError(f"row {row}: invalid JSON ({exc.msg})", path) from None
                continue
            if not isinstance(value, dict):
                raise BevbuildError(f"row {row} is {type(value).__name__}, not an object", path)
            pos = end
            yield value
            row += 1
            sep = skip_space()
            if sep == "]":
                return
            if sep == "":
                raise BevbuildError(f"row {row - 1}: the table ends before its closing ']'", path)
            if sep != ",":
                raise BevbuildError(f"row {row - 1}: expected ',' or ']' after it", path)
            pos += 1
            skip_space()
