"""Reading zarr arrays whose metadata anyone may have written (a dataset, a predictions store)
within bounds, so that no store can make a reader grow without limit or block:

- before any chunk is decoded, what a read decodes (one chunk plus the block read, from the
  shape, chunk shape and dtype in zarr.json) is checked against `memory.read_budget()`;
- before a chunk is read, its file is checked to be a regular file no larger than its chunk
  could take compressed (a chunk symlinked to /dev/zero, a FIFO or a folder is refused, and a
  symlink loop is named), and, where a store must hold every chunk, to be there.

Every refusal is a `BevbuildError` of one line naming the store and the array. What a
store's zarr.json says (its format and recorded attributes) is read here too, without
opening the store, so a damaged store can still be named.
"""

from __future__ import annotations

import errno
import itertools
import json
import math
import os
import stat
from pathlib import Path

from .errors import BevbuildError
from .memory import gigabytes, read_budget


def _at(where: str) -> str:
    return f"{where}: " if where else ""


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return f"{type(exc).__name__}: {text[:200]}"


def zarr_metadata(folder: str | Path) -> dict:
    """The zarr.json of the group or array in `folder` ({} where it holds no JSON object);
    OSError or ValueError when it cannot be read or parsed."""
    meta = json.loads((Path(folder) / "zarr.json").read_text())
    return meta if isinstance(meta, dict) else {}


def zarr_attributes(folder: str | Path) -> dict:
    """The attributes in `folder`'s zarr.json ({} when none, or not an object); OSError or
    ValueError when zarr.json cannot be read or parsed."""
    attrs = zarr_metadata(folder).get("attributes")
    return attrs if isinstance(attrs, dict) else {}


def open_array(group, name: str, folder: Path, where: str, path: Path):
    """`group[name]` (the array stored in `folder`); a missing array, a symlink loop or
    metadata zarr cannot read (garbage zarr.json, an unknown codec or data type) is one line."""
    try:
        os.stat(folder / "zarr.json")
    except FileNotFoundError:
        raise BevbuildError(f"{_at(where)}no array {name!r}", path) from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise BevbuildError(f"{_at(where)}array {name!r} is a symlink loop", path) from None
        raise BevbuildError(f"{_at(where)}array {name!r}: cannot read zarr.json ({exc.strerror})",
                            path) from None  # fmt: skip
    try:
        return group[name]
    except Exception as exc:  # zarr raises many types for metadata it cannot read
        raise BevbuildError(
            f"{_at(where)}array {name!r}: unreadable zarr.json ({one_line(exc)})", path
        ) from None


def _stored_chunk_shape(array) -> tuple[int, ...]:
    """The shape of what one chunk file holds (a shard's, for a sharded array)."""
    grid = getattr(array.metadata, "chunk_grid", None)
    shape = getattr(grid, "chunk_shape", None) or array.metadata.chunks
    return tuple(int(c) for c in shape)


def itemsize(array) -> int:
    return int(getattr(array.dtype, "itemsize", 0) or 8)


def check_read(array, name: str, block: tuple[int, ...], where: str, path: Path,
               budget: int | None = None) -> int:  # fmt: skip
    """The bytes reading a `block` of `array` decodes at once (the block plus one chunk);
    BevbuildError when that exceeds `budget` (default `memory.read_budget()`)."""
    size = itemsize(array)
    need = (math.prod(int(c) for c in array.chunks) + math.prod(block)) * size
    budget = read_budget() if budget is None else budget
    if need > budget:
        raise BevbuildError(
            f"{_at(where)}array {name!r} ({array.dtype}, shape {tuple(array.shape)}, chunks"
            f" {tuple(array.chunks)}) needs about {gigabytes(need)} to read"
            f" {'the whole array' if tuple(block) == tuple(array.shape) else 'one sample'},"
            f" more than the {gigabytes(budget)} a read may take (half the available memory);"
            " write it in smaller chunks",
            path,
        )
    return need


def max_chunk_file_bytes(array) -> int:
    """The largest file a chunk can be: its raw bytes plus any codec's overhead (zstd, blosc
    and gzip add well under 1/64 and a small header)."""
    raw = math.prod(_stored_chunk_shape(array)) * itemsize(array)
    return raw + raw // 64 + 65536


def check_chunk_files(array, folder: Path, block: tuple[tuple[int, int], ...], name: str,
                      where: str, path: Path, required: bool) -> None:  # fmt: skip
    """Check the chunk files holding `block` ((start, stop) per dimension) of `array`, stored
    in `folder`: each a regular file of at most `max_chunk_file_bytes`; when `required`, each
    present (zarr reads a missing chunk as its fill value)."""
    shape = _stored_chunk_shape(array)
    ranges = [
        range(start // c, (max(stop, start + 1) - 1) // c + 1)
        for (start, stop), c in zip(block, shape, strict=True)
    ]
    limit = max_chunk_file_bytes(array)
    for coords in itertools.product(*ranges):
        key = array.metadata.encode_chunk_key(coords)
        try:
            info = os.stat(folder / key)
        except FileNotFoundError:
            if required:
                raise BevbuildError(
                    f"{_at(where)}array {name!r}: chunk {key} is missing (a writer stopped"
                    " half-way, or zarr skipped a chunk of fill values: write with"
                    " write_empty_chunks)",
                    path,
                ) from None
            continue
        except OSError as exc:
            what = "a symlink loop" if exc.errno == errno.ELOOP else exc.strerror
            raise BevbuildError(
                f"{_at(where)}array {name!r}: chunk {key} is {what}", path
            ) from None
        if not stat.S_ISREG(info.st_mode):
            raise BevbuildError(
                f"{_at(where)}array {name!r}: chunk {key} is not a regular file (a device, a"
                " FIFO or a folder)",
                path,
            )
        if info.st_size > limit:
            raise BevbuildError(
                f"{_at(where)}array {name!r}: chunk {key} is {info.st_size} bytes, more than a"
                f" chunk of {shape} {array.dtype} can take ({limit})",
                path,
            )


def whole(array) -> tuple[tuple[int, int], ...]:
    return tuple((0, int(n)) for n in array.shape)
