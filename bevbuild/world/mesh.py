"""The static world's mesh: triangles with a CARLA tag and an instance id each (0 for surfaces,
one id per object), the builder that collects them, and the primitives they are made of,
many objects at once: boxes, prisms, lumpy ellipsoids, strips and grids of triangles (each
object primitive returns (V, T, owner per triangle)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    vertices: np.ndarray  # (V, 3) float32, world
    triangles: np.ndarray  # (T, 3) uint32
    label: np.ndarray  # (T,) uint16 CARLA tag
    instance: np.ndarray  # (T,) uint32, 0 for surfaces

    def __len__(self) -> int:
        return len(self.triangles)


class MeshBuilder:
    """Collects triangle soups with a label and instance per triangle."""

    def __init__(self, first_instance: int = 1):
        self._v: list[np.ndarray] = []
        self._t: list[np.ndarray] = []
        self._label: list[np.ndarray] = []
        self._inst: list[np.ndarray] = []
        self._nv = 0
        self.next_instance = first_instance

    def new_instances(self, k: int) -> np.ndarray:
        ids = np.arange(self.next_instance, self.next_instance + k, dtype=np.uint32)
        self.next_instance += k
        return ids

    def add(self, vertices, triangles, label, instance=0) -> None:
        v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        if not len(t):
            return
        self._v.append(v)
        self._t.append(t + self._nv)
        self._nv += len(v)
        self._label.append(np.broadcast_to(np.asarray(label, dtype=np.uint16), len(t)))
        self._inst.append(np.broadcast_to(np.asarray(instance, dtype=np.uint32), len(t)))

    def add_parts(self, parts, label_of_part, instance_of_object) -> None:
        """Add (V, T, owner, part) from a primitive; labels per part, instances per owner."""
        v, t, owner, part = parts
        self.add(v, t, np.asarray(label_of_part)[part], np.asarray(instance_of_object)[owner])

    def build(self) -> Mesh:
        if not self._t:
            return Mesh(
                np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32),
                np.zeros(0, np.uint16), np.zeros(0, np.uint32),
            )  # fmt: skip
        return Mesh(
            np.concatenate(self._v).astype(np.float32),
            np.concatenate(self._t).astype(np.uint32),
            np.concatenate(self._label),
            np.concatenate(self._inst),
        )


_BOX_V = np.array(
    [[x, y, z] for z in (0, 1) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], dtype=np.float64
)
_BOX_T = np.array(
    [
        [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
        [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
    ]
)  # fmt: skip


def _rot(yaw) -> tuple[np.ndarray, np.ndarray]:
    return np.cos(yaw), np.sin(yaw)


def boxes(cx, cy, z0, z1, length, width, yaw=0.0):
    """Oriented boxes: centre (cx, cy), from z0 to z1, `length` along yaw."""
    cx, cy, z0, z1, length, width, yaw = np.broadcast_arrays(
        *(np.asarray(a, dtype=np.float64) for a in (cx, cy, z0, z1, length, width, yaw))
    )
    k = cx.size
    c, s = _rot(yaw.reshape(-1, 1))
    lx = _BOX_V[:, 0] * length.reshape(-1, 1)
    ly = _BOX_V[:, 1] * width.reshape(-1, 1)
    x = cx.reshape(-1, 1) + c * lx - s * ly
    y = cy.reshape(-1, 1) + s * lx + c * ly
    z = z0.reshape(-1, 1) + _BOX_V[:, 2] * (z1 - z0).reshape(-1, 1)
    v = np.stack([x, y, z], -1).reshape(-1, 3)
    t = (_BOX_T[None] + 8 * np.arange(k)[:, None, None]).reshape(-1, 3)
    return v, t, np.repeat(np.arange(k), 12)


def prisms(cx, cy, z0, z1, radius, sides: int = 8):
    """Vertical n-gon prisms (poles, trunks, pedestrians), with a top cap."""
    cx, cy, z0, z1, radius = np.broadcast_arrays(
        *(np.asarray(a, dtype=np.float64) for a in (cx, cy, z0, z1, radius))
    )
    k = cx.size
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    px = cx.reshape(-1, 1) + radius.reshape(-1, 1) * np.cos(a)
    py = cy.reshape(-1, 1) + radius.reshape(-1, 1) * np.sin(a)
    bottom = np.stack([px, py, np.broadcast_to(z0.reshape(-1, 1), px.shape)], -1)
    top = np.stack([px, py, np.broadcast_to(z1.reshape(-1, 1), px.shape)], -1)
    v = np.concatenate([bottom, top], 1).reshape(-1, 3)
    i = np.arange(sides)
    j = (i + 1) % sides
    side = np.concatenate([np.stack([i, j, j + sides], 1), np.stack([i, j + sides, i + sides], 1)])
    cap = np.stack(
        [np.full(sides - 2, sides), np.arange(1, sides - 1) + sides, np.arange(2, sides) + sides], 1
    )
    t1 = np.concatenate([side, cap])
    t = (t1[None] + 2 * sides * np.arange(k)[:, None, None]).reshape(-1, 3)
    return v, t, np.repeat(np.arange(k), len(t1))


def _icosphere() -> tuple[np.ndarray, np.ndarray]:
    p = (1 + 5**0.5) / 2
    v = [[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p],
         [0, 1, -p], [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]]  # fmt: skip
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]  # fmt: skip
    verts = [np.array(x, float) / np.linalg.norm(x) for x in v]
    mid: dict = {}
    faces = []
    for a, b, c in f:
        ids = []
        for u, w in ((a, b), (b, c), (c, a)):
            key = (min(u, w), max(u, w))
            if key not in mid:
                m = verts[u] + verts[w]
                verts.append(m / np.linalg.norm(m))
                mid[key] = len(verts) - 1
            ids.append(mid[key])
        ab, bc, ca = ids
        faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
    return np.array(verts), np.array(faces)


_SPHERE_V, _SPHERE_T = _icosphere()  # 42 vertices, 80 triangles


def blobs(cx, cy, cz, rx, ry, rz, rng: np.random.Generator, lumpiness: float = 0.18):
    """Lumpy ellipsoids (tree crowns, bushes)."""
    cx, cy, cz, rx, ry, rz = np.broadcast_arrays(
        *(np.asarray(a, dtype=np.float64) for a in (cx, cy, cz, rx, ry, rz))
    )
    k = cx.size
    n = len(_SPHERE_V)
    jitter = 1 + lumpiness * (rng.random((k, n)) - 0.5)
    unit = _SPHERE_V[None] * jitter[..., None]
    v = np.stack(
        [
            cx.reshape(-1, 1) + rx.reshape(-1, 1) * unit[..., 0],
            cy.reshape(-1, 1) + ry.reshape(-1, 1) * unit[..., 1],
            cz.reshape(-1, 1) + rz.reshape(-1, 1) * unit[..., 2],
        ],
        -1,
    ).reshape(-1, 3)
    t = (_SPHERE_T[None] + n * np.arange(k)[:, None, None]).reshape(-1, 3)
    return v, t, np.repeat(np.arange(k), len(_SPHERE_T))


def strip_triangles(k: int, m: int) -> np.ndarray:
    """Triangles of k strips of m x 2 vertices (vertex (i, j, side) at (i*m + j)*2 + side)."""
    j = np.arange(m - 1)
    a = j * 2
    quad = np.concatenate([np.stack([a, a + 1, a + 3], 1), np.stack([a, a + 3, a + 2], 1)])
    return (quad[None] + 2 * m * np.arange(k)[:, None, None]).reshape(-1, 3)


def grid_triangles(ny: int, nx: int) -> np.ndarray:
    idx = np.arange(ny * nx).reshape(ny, nx)
    a, b = idx[:-1, :-1].reshape(-1), idx[:-1, 1:].reshape(-1)
    c, d = idx[1:, 1:].reshape(-1), idx[1:, :-1].reshape(-1)
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
