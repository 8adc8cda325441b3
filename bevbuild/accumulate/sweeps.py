"""Which points of a sweep are accumulated, and one sweep as a fine world map.

- `SweepFilter`: the points a map keeps: below `max_height` above the ground, and not of a
  dynamic class (by label) or not similar enough to `dynamic` (open-vocabulary).
- `fit_dynamic`: a sequence's `dynamic` filter, τ of cos(h, e_dynamic) fit as fit-thresholds
  fits its thresholds, and the classes it drops.
- `sweep_map`: one sweep's points deskewed (if asked), filtered, moved into the world frame by
  the sweep's pose, as a fine world map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..taxonomy import rows_of
from .bev import FineMap
from .odometry import deskew_points


@dataclass(frozen=True, kw_only=True)
class SweepFilter:
    """Which points of a sweep a map keeps: below `max_height` above the ground, and not of a
    dynamic class (by label) or not similar enough to `dynamic` (open-vocabulary)."""

    mode: str  # "counts" (labelled logs) or "dense" (open-vocabulary logs)
    mount_height: float  # sensor height above the ground (m)
    max_height: float  # the recipe's max_height_m
    lookup: np.ndarray  # label id -> taxonomy row (-1: not a class)
    keep: np.ndarray  # (C,) bool: the classes kept (counts)
    dynamic: np.ndarray  # (D,) the `dynamic` query embedding
    tau: float | None  # the dynamic filter's threshold (dense), None: no filter
    period_s: float  # seconds per sweep (deskewing)


def fit_dynamic(
    tax, histogram: np.ndarray | None, *, enabled: bool, max_per_class: int, seed: int
) -> dict:
    """τ of the `dynamic` filter: the fit-thresholds logistic regression of cos(h, e_dynamic)
    against membership of `dynamic`, on the log's points (their classes' h*); on the taxonomy's
    classes, one sample each, where the log lacks members or non-members (or has no labels).
    """
    from threadpoolctl import threadpool_limits

    from ..thresholds import fit_logistic_threshold

    num = len(tax)
    member = tax.membership("dynamic")
    out = {"enabled": bool(enabled), "tau": None, "keep": np.ones(num, bool)}
    if not enabled or not member.any() or member.all():
        out["enabled"] = False
        return out
    sims = tax.embedding_table @ tax.query_embedding("dynamic")
    limit = max_per_class
    # one BLAS thread: the fit's sums then add up in one order, so τ is the same to the last
    # bit whichever process (a pool worker, a Ray task, this one) fits it
    with threadpool_limits(limits=1, user_api="blas"):
        if histogram is not None and histogram[member].sum() and histogram[~member].sum():
            rng = np.random.default_rng(seed)
            counts = np.zeros(num, np.int64)
            for side in (member, ~member):
                h = np.where(side, histogram, 0)
                if h.sum() > limit:  # the same draw as sampling points without replacement
                    h = rng.multivariate_hypergeometric(h, limit)
                counts += h
            fit = fit_logistic_threshold(
                np.repeat(sims, counts), np.repeat(member, counts), max_per_class=limit, seed=seed
            )
            out["fit_on"] = "points"
        else:
            fit = fit_logistic_threshold(sims, member, max_per_class=limit, seed=seed)
            out["fit_on"] = "classes"
    out.update({k: float(getattr(fit, k)) for k in ("tau", "w", "b", "balanced_accuracy")})
    out["keep"] = ~(sims > fit.tau)
    out["dropped_classes"] = [
        c.name for c, k in zip(tax.classes, out["keep"], strict=True) if not k
    ]
    return out


def sweep_map(
    frame, pose: np.ndarray, points: SweepFilter, fine: float, delta: np.ndarray | None = None
) -> FineMap:
    """One sweep's (a logs.Frame) points that `points` keeps as a fine world map of cell
    `fine` (m), deskewed by `delta` (the motion over the sweep) if given."""
    xyz = frame.xyz
    if delta is not None and len(xyz):
        xyz = deskew_points(xyz, frame.t, delta, points.period_s)
    keep = xyz[:, 2] + points.mount_height <= points.max_height
    label = emb = None
    if points.mode == "counts":
        lookup = points.lookup
        rows = rows_of(lookup, frame.label)
        keep &= rows >= 0
        keep[keep] = np.asarray(points.keep)[rows[keep]]
        label = rows[keep]
    else:
        e = frame.embedding[keep].astype(np.float32)
        norm = np.linalg.norm(e, axis=1)
        e = np.divide(e, norm[:, None], out=np.zeros_like(e), where=norm[:, None] > 0)
        if points.tau is not None:
            static = e @ np.asarray(points.dynamic, np.float32) <= points.tau
            static &= norm > 0
        else:
            static = norm > 0
        keep[keep] = static
        emb = e[static]
    # (np.compress: the rows of xyz[keep], faster)
    world = np.compress(keep, xyz, axis=0).astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    return FineMap.from_points(world[:, :2], fine, label=label, emb=emb)
