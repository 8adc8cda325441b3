"""The registration mask's shortcuts (accumulate/ground_removal.py) give the answers of the
plain computations: `plane_rms_above` that of a least-squares solve over every point, the
mask by label id that of the taxonomy's classes, for every uint16 id."""

from __future__ import annotations

import numpy as np
import pytest

from bevbuild.accumulate.ground_removal import (
    GROUND_AFTER_SWEEPS,
    PLANE_SUBSET_STRIDE,
    plane_rms_above,
    registration_mask,
)
from bevbuild.logs import Frame
from bevbuild.taxonomy import Taxonomy

THRESHOLD = 0.003


def _lstsq_rms(xyz: np.ndarray) -> float:
    """RMS height residual of the least-squares plane z = ax + by + c (a solve of the N x 3
    system, not the normal equations)."""
    design = np.c_[xyz[:, :2].astype(np.float64), np.ones(len(xyz))]
    z = xyz[:, 2].astype(np.float64)
    coef = np.linalg.lstsq(design, z, rcond=None)[0]
    return float(np.sqrt(np.mean((z - design @ coef) ** 2)))


def _plane(rng, n: int, noise: float) -> np.ndarray:
    xy = rng.uniform(-40, 40, (n, 2))
    z = 0.03 * xy[:, 0] - 0.02 * xy[:, 1] - 1.8 + rng.normal(0, noise, n)
    return np.c_[xy, z].astype(np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_plane_rms_above_answers_as_a_least_squares_solve(seed):
    rng = np.random.default_rng(seed)
    cases = [_plane(rng, n, noise) for n in (3, 4, 17, 300, 20000) for noise in (0.0, 0.05)]
    # around the threshold: the subset's bound cannot decide, the full computation does
    cases += [_plane(rng, 20000, noise) for noise in (0.0025, 0.0029, 0.0031, 0.0035, 0.006)]
    # every PLANE_SUBSET_STRIDE-th point off the plane, the rest on it: the subset (those
    # points) is far rougher than the whole, which is below the threshold
    odd = _plane(rng, 20000, 0.0)
    odd[::PLANE_SUBSET_STRIDE, 2] += rng.normal(0, 0.008, len(odd[::PLANE_SUBSET_STRIDE]))
    cases.append(odd)
    rough = odd.copy()  # ... and far above it: the subset decides alone
    rough[::PLANE_SUBSET_STRIDE, 2] += rng.normal(0, 0.2, len(rough[::PLANE_SUBSET_STRIDE]))
    cases.append(rough)
    answers = []
    for xyz in cases:
        want = _lstsq_rms(xyz) > THRESHOLD if len(xyz) >= 4 else False
        assert plane_rms_above(xyz, THRESHOLD) == want
        answers.append(want)
    assert any(answers) and not all(answers)
    assert _lstsq_rms(odd[::PLANE_SUBSET_STRIDE]) > THRESHOLD > _lstsq_rms(odd)


def _frame(labels: np.ndarray) -> Frame:
    n = len(labels)
    rng = np.random.default_rng(5)
    xyz = rng.uniform(-30, 30, (n, 3)).astype(np.float32)
    return Frame(0, 0.0, None, xyz, np.zeros(n, np.float32), np.zeros(n, np.uint32), labels)


@pytest.mark.parametrize("dtype", [np.uint16, np.int64])
def test_the_mask_by_label_id_is_the_taxonomys_classes_for_every_id(dtype):
    """Every point not of a class that is a member of `ground` or `drivable` (ids that are
    no class, past the lookup too, registered): against the classes looked up one by one."""
    tax = Taxonomy.load("carla")
    lookup = tax.label_lookup()
    ground = tax.membership("ground") | tax.membership("drivable")
    labels = np.r_[np.arange(1 << 16), np.random.default_rng(0).integers(0, 1 << 16, 5000)]
    labels = labels.astype(dtype)
    want = np.ones(len(labels), bool)
    for i, label in enumerate(labels.tolist()):
        row = int(lookup[min(label, len(lookup) - 1)])
        if row >= 0 and ground[row]:
            want[i] = False
    assert want[: len(lookup)].sum() < len(lookup) and want[len(lookup) : 1 << 16].all()
    select = registration_mask(tax, lookup)
    frame = _frame(labels)
    for _ in range(GROUND_AFTER_SWEEPS):  # (then a ground subsample joins)
        np.testing.assert_array_equal(select(frame), want)
