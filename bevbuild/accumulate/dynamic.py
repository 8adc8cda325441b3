"""The `dynamic` filter of a sequence: τ of cos(h, e_dynamic), fit as fit-thresholds fits
its thresholds, and the classes it drops."""

from __future__ import annotations

import numpy as np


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
