"""The static world's mesh: triangles with a CARLA tag and an instance id each (0 for surfaces,
one id per object), and the builder that collects them.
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
