"""Sufficient-similarity thresholds by one-feature logistic regression (paper eq. 36).

τ is the decision boundary −b/w, where the fitted probability of membership is 0.5, clipped
to [−1, 1]. The OV-PWM authors' released code used (0.5 − b)/w, which is not the 0.5
probability point of a logistic model (that is where w·s + b = 0); bevbuild uses −b/w.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class ThresholdFit:
    tau: float
    w: float
    b: float
    n_pos: int
    n_neg: int
    balanced_accuracy: float
    f1: float
    auc: float

    def to_dict(self) -> dict:
        return asdict(self)


def sample_balanced(member: np.ndarray, max_per_class: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of up to `max_per_class` positives and as many negatives, sampled without
    replacement, in sorted order."""
    pos = np.flatnonzero(member)
    neg = np.flatnonzero(~member)
    if len(pos) > max_per_class:
        pos = rng.choice(pos, max_per_class, replace=False)
    if len(neg) > max_per_class:
        neg = rng.choice(neg, max_per_class, replace=False)
    return np.sort(np.concatenate([pos, neg]))


def fit_logistic_threshold(
    similarity: np.ndarray,
    member: np.ndarray,
    *,
    max_per_class: int = 100_000,
    seed: int = 0,
    balanced: bool = True,
) -> ThresholdFit:
    """Fit membership ~ sigmoid(w·similarity + b) and return τ = −b/w with fit quality.

    Raises ValueError when either class is empty (no boundary to fit).
    """
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import balanced_accuracy_score, f1_score, roc_auc_score

    similarity = np.asarray(similarity, dtype=np.float64).reshape(-1)
    member = np.asarray(member, dtype=bool).reshape(-1)
    if member.all() or not member.any():
        raise ValueError("needs both members and non-members to fit a threshold")
    idx = sample_balanced(member, max_per_class, np.random.default_rng(seed))
    s, y = similarity[idx, None], member[idx]
    clf = LogisticRegression(class_weight="balanced" if balanced else None, C=1e4, max_iter=1000)
    clf.fit(s, y)
    w, b = float(clf.coef_[0, 0]), float(clf.intercept_[0])
    tau = float(np.clip(-b / w, -1.0, 1.0)) if w != 0 else (1.0 if b < 0 else -1.0)
    pred = s[:, 0] > tau
    return ThresholdFit(
        tau=tau,
        w=w,
        b=b,
        n_pos=int(y.sum()),
        n_neg=int((~y).sum()),
        balanced_accuracy=float(balanced_accuracy_score(y, pred)),
        f1=float(f1_score(y, pred)),
        auc=float(roc_auc_score(y, s[:, 0])),
    )


def fit_queries(
    queries: list[str], pos: list, neg: list, *, max_per_class: int, seed: int, split: str
) -> tuple[dict[str, dict], dict[str, str]]:
    """Fit each query on its sampled member (`pos`) and non-member (`neg`) similarities:
    ({query: fit as a dict}, {query: why it was skipped})."""
    fitted: dict[str, dict] = {}
    skipped: dict[str, str] = {}
    for k, q in enumerate(queries):
        s_pos, s_neg = pos[k].result(), neg[k].result()
        if len(s_pos) == 0 or len(s_neg) == 0:
            which = "member" if len(s_pos) == 0 else "non-member"
            skipped[q] = f"no {which} cells among the observed cells of split {split!r}"
            continue
        sim = np.concatenate([s_pos, s_neg])
        member = np.concatenate([np.ones(len(s_pos), bool), np.zeros(len(s_neg), bool)])
        fit = fit_logistic_threshold(sim, member, max_per_class=max_per_class, seed=seed)
        fitted[q] = fit.to_dict()
    return fitted, skipped
