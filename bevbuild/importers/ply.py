"""The `vertex` element of a PLY point cloud, read by plyfile (ascii or binary).

CARLA's `SemanticLidarMeasurement.save_to_disk` writes ascii `x y z CosAngle ObjIdx ObjTag`;
most other LiDAR tools write binary_little_endian. Each vertex property must be a scalar, one
column a property. Every problem is a one-line `BevbuildError` naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyHeaderParseError, PlyListProperty, PlyParseError

from ..errors import BevbuildError


def _one_line(exc: Exception) -> str:
    return " ".join(str(exc).split())


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """The vertex properties of a PLY file: name -> (N,) array of the declared type."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            ply = PlyData.read(f)
    except OSError as exc:
        raise BevbuildError(f"cannot read: {exc.strerror or exc}", path) from None
    except PlyHeaderParseError as exc:
        raise BevbuildError(f"bad PLY header: {_one_line(exc)}", path) from None
    except (PlyParseError, ValueError, OverflowError) as exc:  # a body that does not fit
        raise BevbuildError(f"bad PLY: {_one_line(exc)}", path) from None
    if "vertex" not in ply:
        raise BevbuildError("bad PLY header: no 'vertex' element", path)
    vertex = ply["vertex"]
    if any(isinstance(p, PlyListProperty) for p in vertex.properties):
        raise BevbuildError("bad PLY header: list properties in 'vertex' are not supported", path)
    if not vertex.properties:
        raise BevbuildError("bad PLY header: 'vertex' has no properties", path)
    table = vertex.data
    # Native byte order and owned memory, so callers can compute with the columns freely.
    return {
        p.name: table[p.name].astype(table[p.name].dtype.newbyteorder("="))
        for p in vertex.properties
    }
