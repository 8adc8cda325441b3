"""A small PLY reader for point clouds: the `vertex` element, ascii or binary, vectorised.

Enough for what LiDAR tools write (CARLA's `SemanticLidarMeasurement.save_to_disk` writes ascii
`x y z CosAngle ObjIdx ObjTag`; most other tools write binary_little_endian): scalar vertex
properties of any PLY type, comments and obj_info lines, elements before or after the vertex
element as long as the ones before it have no list properties. Every problem is a one-line
`BevbuildError` naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import BevbuildError

# PLY type names (both the original and the sized spellings) -> numpy type codes.
PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
_END = b"end_header"


class _Element:
    def __init__(self, name: str, count: int):
        self.name = name
        self.count = count
        self.properties: list[tuple[str, str]] = []  # (name, numpy code)
        self.has_list = False


def _parse_header(head: str, path: Path) -> tuple[str, list[_Element]]:
    lines = head.splitlines()
    if not lines or lines[0].strip() != "ply":
        raise BevbuildError("bad PLY header: the file does not start with 'ply'", path)
    fmt = None
    elements: list[_Element] = []
    for number, raw in enumerate(lines[1:], start=2):
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        key = words[0]
        if key == "format":
            if len(words) != 3 or words[1] not in FORMATS:
                raise BevbuildError(f"bad PLY header: unsupported format {raw.strip()!r}", path)
            fmt = words[1]
        elif key == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise BevbuildError(f"bad PLY header line {number}: {raw.strip()!r}", path)
            elements.append(_Element(words[1], int(words[2])))
        elif key == "property":
            if not elements:
                raise BevbuildError(f"bad PLY header line {number}: property before element", path)
            if len(words) >= 2 and words[1] == "list":
                elements[-1].has_list = True
                continue
            if len(words) != 3 or words[1] not in PLY_TYPES:
                raise BevbuildError(
                    f"bad PLY header line {number}: unknown property {raw.strip()!r}", path
                )
            elements[-1].properties.append((words[2], PLY_TYPES[words[1]]))
        else:
            raise BevbuildError(f"bad PLY header line {number}: {raw.strip()!r}", path)
    if fmt is None:
        raise BevbuildError("bad PLY header: no format line", path)
    return fmt, elements


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """The vertex properties of a PLY file: name -> (N,) array of the declared type."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BevbuildError(f"cannot read: {exc.strerror or exc}", path) from None
    end = data.find(_END)
    if end < 0:
        raise BevbuildError("bad PLY header: no 'end_header' line", path)
    newline = data.find(b"\n", end)
    if newline < 0:
        raise BevbuildError("bad PLY header: nothing after 'end_header'", path)
    try:
        head = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise BevbuildError("bad PLY header: not ASCII text", path) from None
    fmt, elements = _parse_header(head, path)
    body = newline + 1

    index = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
    if index is None:
        raise BevbuildError("bad PLY header: no 'vertex' element", path)
    vertex = elements[index]
    if vertex.has_list:
        raise BevbuildError("bad PLY header: list properties in 'vertex' are not supported", path)
    if not vertex.properties:
        raise BevbuildError("bad PLY header: 'vertex' has no properties", path)
    names = [name for name, _ in vertex.properties]
    if len(set(names)) != len(names):
        raise BevbuildError(f"bad PLY header: repeated vertex property in {names}", path)
    before = elements[:index]
    if any(e.has_list for e in before):
        raise BevbuildError("elements with list properties before 'vertex' are not supported", path)

    if fmt == "ascii":
        return _read_ascii(data[body:], vertex, before, index == len(elements) - 1, path)
    endian = FORMATS[fmt]
    dtype = np.dtype([(name, endian + code) for name, code in vertex.properties])
    offset = body + sum(
        e.count * np.dtype([(n, endian + c) for n, c in e.properties]).itemsize for e in before
    )
    need = vertex.count * dtype.itemsize
    if len(data) - offset < need:
        raise BevbuildError(
            f"truncated PLY: {vertex.count} vertices need {need} bytes, "
            f"the file has {max(len(data) - offset, 0)} after the header",
            path,
        )
    table = np.frombuffer(data, dtype=dtype, count=vertex.count, offset=offset)
    # Native byte order and owned memory, so callers can compute with the columns freely.
    return {name: table[name].astype(table[name].dtype.newbyteorder("=")) for name in names}


def _read_ascii(
    text: bytes, vertex: _Element, before: list[_Element], last: bool, path: Path
) -> dict[str, np.ndarray]:
    skip = sum(e.count for e in before)  # one line per item of the elements before vertex
    if skip:
        rest = text.split(b"\n", skip)
        text = rest[skip] if len(rest) > skip else b""
    k = len(vertex.properties)
    need = vertex.count * k
    # bytes.split splits on whitespace in C; one float64 conversion holds every PLY type exactly
    # (uint32 included). With no element after vertex, the body must hold exactly its values.
    tokens = text.split() if last else text.split(None, need)
    if len(tokens) < need or (last and len(tokens) != need):
        raise BevbuildError(
            f"ascii PLY body has {len(tokens)} values for {vertex.count} vertices x {k} properties",
            path,
        )
    try:
        values = np.array(tokens[:need], dtype=np.float64).reshape(vertex.count, k)
    except ValueError as exc:
        raise BevbuildError(f"ascii PLY body: {exc}", path) from None
    out = {}
    for j, (name, code) in enumerate(vertex.properties):
        column = values[:, j]
        if code[0] in "iu":
            info = np.iinfo(code)
            ok = (column == np.round(column)) & (column >= info.min) & (column <= info.max)
            if not ok.all():
                shown = column[~ok][0]
                raise BevbuildError(f"ascii PLY: {name} value {float(shown):g} is not {code}", path)
        out[name] = column.astype(code)
    return out
