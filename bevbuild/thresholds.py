"""Sufficient-similarity thresholds by one-feature logistic regression (paper eq. 36).

τ is the decision boundary −b/w, where the fitted probability of membership is 0.5, clipped
to [−1, 1]. The OV-PWM authors' released code used (0.5 − b)/w, which is not the 0.5
probability point of a logistic model (that is where w·s + b = 0); bevbuild uses −b/w.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .cell_embedding import embedding_norm, gram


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


# ---- the fit-thresholds stage ---------------------------------------------------------------

HIST_BINS = 200  # similarity histogram bins over [-1, 1]


class _Reservoir:
    """A uniform sample without replacement of at most `k` values from a stream.

    Every streamed value carries a uniform random key; the sample is the `k` smallest keys
    seen, kept without holding the stream: once full, only keys below the current cut can
    enter. The result depends only on the keys, so a fixed seed gives a fixed sample.
    """

    def __init__(self, k: int):
        self.k = k
        self.keys = np.empty(0)
        self.values = np.empty(0, np.float32)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_n = 0
        self.cut = np.inf

    def add(self, keys: np.ndarray, values: np.ndarray) -> None:
        if np.isfinite(self.cut):
            keep = keys < self.cut
            keys, values = keys[keep], values[keep]
        if len(keys):
            self._pending.append((keys, values))
            self._pending_n += len(keys)
            if self._pending_n > 2 * self.k:
                self._compact()

    def _compact(self) -> None:
        keys = np.concatenate([self.keys, *(k for k, _ in self._pending)])
        values = np.concatenate([self.values, *(v for _, v in self._pending)])
        self._pending, self._pending_n = [], 0
        if len(keys) > self.k:
            part = np.argpartition(keys, self.k - 1)[: self.k]
            keys, values = keys[part], values[part]
            self.cut = float(keys.max())
        order = np.argsort(keys, kind="stable")
        self.keys, self.values = keys[order], values[order]

    def result(self) -> np.ndarray:
        self._compact()
        return self.values


def _open_store(path):
    from .dataset import open_dataset

    return open_dataset(path)


def cell_statistics(
    counts: np.ndarray, table: np.ndarray, queries: np.ndarray, members: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per observed cell of a (..., C) count map: cos(cell embedding, e_q) and the share of
    its points in member classes, both (n_observed, Q), and the flat indices of the cells.

    The cell embedding is normalise(counts @ E); its norm comes from the C×C Gram matrix of
    E, so the D-dimensional embedding is never formed (C ≪ D).
    """
    c = counts.reshape(-1, counts.shape[-1])
    total = c.sum(axis=1, dtype=np.int64)
    cells = np.flatnonzero(total > 0)
    c = c[cells].astype(np.float32)
    norm = embedding_norm(c, gram(table), floor=1e-12)
    sim = (c @ (table @ queries.T)) / norm[:, None]
    share = (c @ members.astype(np.float32)) / total[cells, None]
    return np.clip(sim, -1.0, 1.0), share, cells


def fit_thresholds(
    ws,
    recipe,
    *,
    split: str | None = None,
    queries: list[str] | None = None,
    progress: bool = True,
) -> dict:
    """Fit τ_q for every query on the observed cells of x* in `split`; write ws.thresholds,
    a histogram PNG per query under ws.figures/thresholds/, and return thresholds.json."""
    from .atomic import write_json
    from .errors import BevbuildError
    from .taxonomy import Taxonomy

    cfg = recipe.thresholds
    split = split or cfg.split
    queries = list(queries or cfg.queries)
    if not queries:
        raise BevbuildError("no queries to fit", recipe.source)
    path = ws.dataset(split)
    if not path.exists():
        raise BevbuildError(f"no dataset for split {split!r}; run `bevbuild accumulate`", path)
    store = _open_store(path)
    attrs = store.attrs
    if attrs.get("mode") != "counts":
        raise BevbuildError(
            "dataset stores dense embeddings without class labels; fit-thresholds needs per-cell"
            " class counts (a taxonomy-labelled source) to know which cells are members",
            path,
        )
    tax = Taxonomy.load(recipe.taxonomy, recipe.embeddings)
    for q in queries:
        if not tax.is_term(q):
            raise BevbuildError(
                f"query {q!r} is not a term of taxonomy {tax.name!r}, so no cell has a membership"
                " label for it (see `bevbuild taxonomy show`)",
                tax.path,
            )
    table = np.asarray(store.embedding_table, dtype=np.float32)
    if list(attrs.get("class_names", tax.names)) != tax.names or table.shape[0] != len(tax):
        raise BevbuildError(
            f"dataset classes differ from taxonomy {tax.name!r}; rerun `bevbuild accumulate`", path
        )
    if attrs.get("embedding_model") not in (None, tax.embedding_model):
        raise BevbuildError(
            f"dataset embeddings are from {attrs.get('embedding_model')!r}, the recipe's taxonomy"
            f" from {tax.embedding_model!r}; rerun `bevbuild accumulate`",
            path,
        )
    q_emb = np.stack([tax.query_embedding(q) for q in queries]).astype(np.float32)
    members = np.stack([tax.membership(q) for q in queries], axis=1)  # (C, Q)

    rng = np.random.default_rng(recipe.seed)
    pos = [_Reservoir(cfg.max_per_class) for _ in queries]
    neg = [_Reservoir(cfg.max_per_class) for _ in queries]
    hist = np.zeros((len(queries), 2, HIST_BINS), np.int64)  # [query, member?, bin]
    totals = np.zeros((len(queries), 2), np.int64)
    n = len(store)
    from .progress import bar as progress_bar

    bar = progress_bar(progress, transient=True)
    with bar:
        task = bar.add_task(f"thresholds on {split}", total=n)
        for i in range(n):
            _, future = store.counts(i)
            sim, share, _ = cell_statistics(future, table, q_emb, members)
            keys = rng.random(len(sim))
            member = share >= cfg.member_fraction
            bins = np.clip(((sim + 1.0) * (HIST_BINS / 2)).astype(np.int64), 0, HIST_BINS - 1)
            for k in range(len(queries)):
                m = member[:, k]
                hist[k, 1] += np.bincount(bins[m, k], minlength=HIST_BINS)
                hist[k, 0] += np.bincount(bins[~m, k], minlength=HIST_BINS)
                totals[k] += (int((~m).sum()), int(m.sum()))
                pos[k].add(keys[m], sim[m, k])
                neg[k].add(keys[~m], sim[~m, k])
            bar.advance(task)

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
        fit = fit_logistic_threshold(sim, member, max_per_class=cfg.max_per_class, seed=recipe.seed)
        fitted[q] = fit.to_dict()
    if not fitted:
        raise BevbuildError(
            "no query could be fit: " + "; ".join(f"{q}: {r}" for q, r in skipped.items()), path
        )
    result = {
        "queries": fitted,
        "embedding_model": tax.embedding_model,
        "dataset": {
            "split": split,
            "path": str(path),
            "samples": n,
            "recipe_hash": attrs.get("recipe_hash"),
        },
        "member_fraction": cfg.member_fraction,
        "taxonomy": tax.name,
        "seed": recipe.seed,
        "max_per_class": cfg.max_per_class,
        "observed_cells": {
            q: {"members": int(t[1]), "non_members": int(t[0])}
            for q, t in zip(queries, totals, strict=True)
        },
        "skipped": skipped,
        "recipe_hash": recipe.section_hash("thresholds", "seed", "taxonomy", "embeddings"),
    }
    write_histograms(ws.figures / "thresholds", queries, hist, fitted)
    write_json(ws.thresholds, result)
    return result


def query_slug(query: str) -> str:
    import re

    return re.sub(r"[^0-9a-z]+", "-", query.lower()).strip("-") or "query"


def write_histograms(directory, queries, hist: np.ndarray, fitted: dict) -> list:
    """One PNG per query: similarity histograms of members and non-members, τ marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .atomic import atomic_dir

    edges = np.linspace(-1.0, 1.0, HIST_BINS + 1)
    centres = (edges[:-1] + edges[1:]) / 2
    written = []
    with atomic_dir(directory) as tmp:
        for k, q in enumerate(queries):
            fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
            for cls, label, color in ((1, "members", "tab:green"), (0, "non-members", "tab:red")):
                h = hist[k, cls]
                if h.sum():
                    dens = h / (h.sum() * (edges[1] - edges[0]))
                    ax.fill_between(centres, dens, step="mid", alpha=0.4, color=color)
                    ax.step(centres, dens, where="mid", color=color, label=f"{label} ({h.sum():,})")
            title = f"{q!r}"
            if q in fitted:
                tau = fitted[q]["tau"]
                ax.axvline(tau, color="k", ls="--", label=f"τ = {tau:.3f}")
                title += (
                    f"  AUC {fitted[q]['auc']:.3f}, bal. acc. {fitted[q]['balanced_accuracy']:.3f}"
                )
            else:
                title += " (not fit)"
            lo = edges[np.flatnonzero(hist[k].sum(0))[[0, -1]]] if hist[k].sum() else [-1, 1]
            ax.set_xlim(max(-1.0, lo[0] - 0.05), min(1.0, lo[1] + 0.06))
            ax.set_xlabel("cos(cell embedding, query embedding)")
            ax.set_ylabel("density")
            ax.set_title(title, fontsize=10)
            ax.legend(fontsize=8)
            fig.tight_layout()
            name = f"{query_slug(q)}.png"
            fig.savefig(tmp / name)
            plt.close(fig)
            written.append(Path(directory) / name)
    return written
