"""A source's label ids checked against its taxonomy: unknown ones are an error, or unlabeled."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import BevbuildError


def map_labels(labels: np.ndarray, taxonomy, policy: str, unlabeled: int, path: Path):
    """(uint16 taxonomy ids, number of unknown labels mapped to `unlabeled`).

    Both shipped taxonomies use the source's own label ids, so a known label keeps its id.
    """
    known = taxonomy.known(labels)
    if known.all():
        return labels.astype(np.uint16), 0
    if policy != "unlabeled":
        value = int(labels[~known][0])
        raise BevbuildError(
            f"unknown label {value} (not in taxonomy {taxonomy.name}); set `[import] "
            'unknown_labels = "unlabeled"` in the recipe to import such points as unlabeled',
            path,
        )
    out = np.where(known, labels, unlabeled).astype(np.uint16)
    return out, int((~known).sum())
