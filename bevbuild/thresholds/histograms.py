"""The similarity histograms of fit-thresholds: members and non-members per query, binned over
[-1, 1], and one PNG per query with τ marked (WORKSPACE/figures/thresholds/)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

HIST_BINS = 200  # similarity histogram bins over [-1, 1]


def histogram_bins(similarity: np.ndarray) -> np.ndarray:
    """The bin of each similarity in [-1, 1] (int64, clipped to the HIST_BINS bins)."""
    return np.clip(((similarity + 1.0) * (HIST_BINS / 2)).astype(np.int64), 0, HIST_BINS - 1)


def query_slug(query: str) -> str:
    import re

    return re.sub(r"[^0-9a-z]+", "-", query.lower()).strip("-") or "query"


def write_histograms(directory, queries, hist: np.ndarray, fitted: dict) -> list:
    """One PNG per query: similarity histograms of members and non-members, τ marked."""
    from ..atomic import atomic_dir
    from ..plotting import pyplot

    plt = pyplot()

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
