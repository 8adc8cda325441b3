"""Training curves like the paper's Figure 4: ELBO (28), cosine distance (31), the posterior
KL (29) and the posterior-matching KL (30) against iterations, from `log.jsonl`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

PANELS = (
    ("elbo", "ELBO (cos + KL prior)"),
    ("cos_distance", "cosine distance"),
    ("kl_prior", "KL(q‖p) per cell"),
    ("kl_pm", "KL(q‖q_pm) per cell"),
)


def read_log(path: str | Path) -> list[dict]:
    records = []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if line:
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line cut short by an interrupted run
    return records


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average (NaN-aware), the same length as `values`."""
    if window <= 1 or len(values) == 0:
        return values
    ok = np.isfinite(values)
    v = np.where(ok, values, 0.0)
    c = np.cumsum(np.insert(v, 0, 0.0))
    n = np.cumsum(np.insert(ok.astype(float), 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(0, idx - window)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (c[idx] - c[lo]) / (n[idx] - n[lo])


def plot_curves(log_path: str | Path, out: str | Path, title: str = "") -> Path | None:
    """Write the four-panel PNG; None when the log has no steps yet."""
    records = read_log(log_path)
    if not records:
        return None
    from ..atomic import atomic_file
    from ..plotting import pyplot

    plt = pyplot()

    step = np.array([r["step"] for r in records], float)
    window = max(1, len(records) // 50)
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.4))
    for ax, (key, label) in zip(axes, PANELS, strict=True):
        y = np.array([np.nan if r.get(key) is None else r[key] for r in records], float)
        ax.plot(step, y, color="0.8", lw=0.6)
        ax.plot(step, smooth(y, window), color="C0", lw=1.5)
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("iteration")
        if np.all(y[np.isfinite(y)] > 0) and np.isfinite(y).any():
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    skipped = sum(bool(r.get("skipped")) for r in records)
    fig.suptitle(
        f"{title}  (steps {int(step[-1])}, skipped {skipped} = {skipped / len(records):.1%})",
        fontsize=10,
    )
    fig.tight_layout()
    with atomic_file(out, "wb") as f:
        fig.savefig(f, format="png", dpi=90)
    plt.close(fig)
    return Path(out)
