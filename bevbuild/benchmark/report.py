"""The benchmark's report: results.json (strict JSON), table.md, the terminal tables and the
figures (best-of-n curves, the paper's Figures 5 and 6)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .predictors import BASELINES


def write_report(directory, recipe, results, inputs, figures, table, unconditional=None):
    """results.json, table.md, the figures and the resolved recipe, written atomically."""
    from ..atomic import atomic_dir, write_text

    with atomic_dir(directory) as tmp:
        # Strict JSON: an undefined value is null, never NaN (a ValueError here is a bug).
        write_text(tmp / "results.json", json.dumps(results, indent=2, allow_nan=False) + "\n")
        write_text(tmp / "table.md", markdown_table(results))
        recipe.write_resolved(tmp)
        basis = pca_basis(table, figures)
        for split, res in results["splits"].items():
            write_curves(tmp / f"curves-{split}.png", split, res, results)
            if figures.get(split):
                write_qualitative(
                    tmp / f"samples-{split}.png", split, figures[split], basis, inputs, results
                )
        if unconditional is not None:
            write_unconditional(tmp / "unconditional.png", unconditional, basis)


# ---- tables -----------------------------------------------------------------------------------


def _fmt(v) -> str:
    return "—" if v is None else f"{v:.2f}"


def _baselines(results: dict) -> list[str]:
    return [b for b in BASELINES if b != results["model"]]


def table_rows(split_result: dict, queries: list[str], n_values: list[int], model: str):
    """Rows of the paper's Table 1 layout: (label, mask, [model per n], [baselines])."""
    methods = split_result["methods"]
    rows = []
    for q in [*queries, "mIoU"]:
        for mask, label in (("all", "All"), ("unobs", "Unobs.")):

            def get(m, q=q, mask=mask):
                if m is None:
                    return [None] * len(n_values)
                return m["miou"][mask] if q == "mIoU" else m["iou"][q][mask]

            row = get(methods.get(model))
            base = [get(methods.get(b))[0] for b in BASELINES if b != model]
            rows.append((q, label, row, base))
    return rows


def summary_rows(results: dict) -> list[tuple]:
    """Per split and mask: mIoU of the model at n = 1, each baseline, the model at n = N and
    the gain: deterministic baselines are one draw, so n = 1 is the fair comparison."""
    model = results["model"]
    rows = []
    for split, res in results["splits"].items():
        methods = res["methods"]
        for mask, label in (("all", "All"), ("unobs", "Unobs.")):
            m = methods[model]["miou"][mask]
            base = [methods[b]["miou"][mask][0] for b in _baselines(results)]
            gain = None if m[0] is None or m[-1] is None else m[-1] - m[0]
            rows.append((split, label, m[0], *base, m[-1], gain))
    return rows


def _summary_head(results: dict) -> list[str]:
    n = results["samples"]
    return ["split", "mask", "model n = 1", *_baselines(results), f"model n = {n}", "gain"]


def _absent_note(res: dict) -> str:
    absent = res.get("absent", {})
    parts = [f"{', '.join(v)} ({k})" for k, v in absent.items() if v]
    if not parts:
        return ""
    return (
        "Absent (no ground-truth member in any sample; left out of mIoU, shown —): "
        + "; ".join(parts)
        + "."
    )


def markdown_table(results: dict) -> str:
    n_values = results["n_values"]
    queries = results["queries"]
    model = results["model"]
    bases = _baselines(results)
    lines = [
        f"# Benchmark of `{model}`: best of N = {results['samples']} samples"
        f" ({results.get('protocol', 'bevbuild-benchmark/2')})",
        "",
        "Pooled IoU in percent (Σ intersection / Σ union over the split) over the cells",
        "observed in x* (All) and observed in x* but not in x (Unobs.); one draw per sample,",
        "chosen jointly over the queries; definitions in docs/metrics.md.",
        "",
        "## mIoU: the model at n = 1 against the baselines, best-of-N beside it",
        "",
    ]
    head = _summary_head(results)
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join(["---"] * 2 + ["---:"] * (len(head) - 2)) + "|")
    for split, label, *vals in summary_rows(results):
        gain = vals[-1]
        cells = [*map(_fmt, vals[:-1]), "—" if gain is None else f"{gain:+.2f}"]
        lines.append("| " + " | ".join([split, label, *cells]) + " |")
    for split, res in results["splits"].items():
        methods = res["methods"]
        lines += ["", f"## {split} ({_count(res)})", ""]
        for fallback in [res.get("odometry_fallback")] if res.get("odometry_fallback") else []:
            lines += [f"Warning: odometry fell back to ground truth for {', '.join(fallback)}.", ""]
        head = ["query", "mask", *[f"n = {n}" for n in n_values], *bases]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "|".join(["---"] * 2 + ["---:"] * (len(head) - 2)) + "|")
        for q, mask, row, base in table_rows(res, queries, n_values, model):
            name = "" if mask != "All" else f"**{q}**" if q == "mIoU" else q
            cells = [name, mask, *map(_fmt, row), *map(_fmt, base)]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
        note = _absent_note(res)
        if note:
            lines += [note, ""]
        names = [model, *bases]
        cos = [methods.get(m, {}).get("cosine", {}) for m in names]
        lines.append(
            "Mean cosine similarity (All / Unobs.): "
            + "; ".join(
                f"{m} {_fmt3(c.get('all'))} / {_fmt3(c.get('unobs'))}"
                for m, c in zip(names, cos, strict=True)
            )
            + "."
        )
        lat = methods.get(model, {}).get("latency")
        if lat is not None:
            lines.append(
                f"Sampling time ({results.get('device', '?')}): {lat['one_map']:.4f} s for one"
                f" map alone; {lat['batched_per_map']:.4f} s per map drawing {lat['n']} in one"
                " batched call."
            )
    return "\n".join(lines) + "\n"


def _count(res: dict) -> str:
    n, total = res["samples"], res.get("dataset_samples", res["samples"])
    return f"{n} samples" if n == total else f"{n} of {total} samples, evenly spaced"


def _fmt3(v) -> str:
    return "—" if v is None else f"{v:.3f}"


def rich_tables(results: dict) -> list:
    """The summary (the model at n = 1 against the baselines) and the table of each split."""
    from rich.table import Table

    n_values = results["n_values"]
    model = results["model"]
    out = []
    summary = Table(
        title=f"mIoU (%): {model!r} at n = 1 against the baselines; best-of-N beside it"
    )
    for k, name in enumerate(_summary_head(results)):
        summary.add_column(name, justify="left" if k < 2 else "right")
    for split, label, *vals in summary_rows(results):
        gain = vals[-1]
        summary.add_row(
            split, label, *map(_fmt, vals[:-1]), "—" if gain is None else f"{gain:+.2f}"
        )
    out.append(summary)
    for split, res in results["splits"].items():
        t = Table(title=f"{split}: IoU (%) best of n, {model!r} ({_count(res)})")
        t.add_column("query")
        t.add_column("mask")
        for n in n_values:
            t.add_column(str(n), justify="right")
        for b in _baselines(results):
            t.add_column(b, justify="right", style="dim")
        for q, mask, row, base in table_rows(res, results["queries"], n_values, model):
            style = "bold" if q == "mIoU" else None
            end = mask == "Unobs."
            label = q if mask == "All" else ""
            t.add_row(label, mask, *map(_fmt, row), *map(_fmt, base), style=style, end_section=end)
        out.append(t)
    return out


# ---- figures --------------------------------------------------------------------------------
@dataclass
class PcaBasis:
    """A fixed projection of embeddings onto RGB, shared by every image of a report."""

    mean: torch.Tensor  # (D,)
    components: torch.Tensor  # (3, D)
    lo: torch.Tensor  # (3,)
    hi: torch.Tensor  # (3,)

    def rgb(self, dense: torch.Tensor) -> np.ndarray:
        """(D, H, W) -> (H, W, 3) in [0, 1]; unobserved (zero) cells white."""
        d = dense.float()
        proj = torch.einsum("dhw,kd->hwk", d - self.mean[:, None, None], self.components)
        rgb = ((proj - self.lo) / (self.hi - self.lo).clamp(min=1e-6)).clamp(0, 1)
        rgb[~(d != 0).any(dim=0)] = 1.0
        return rgb.numpy()


def pca_basis(table: torch.Tensor | None, figures: dict | None = None) -> PcaBasis:
    """PCA of the class embedding table (or, for dense datasets, of the example cells)."""
    if table is not None and table.shape[0] >= 3:
        points = table.float()
    else:
        cells = [ex["future"].flatten(1).T for exs in (figures or {}).values() for ex in exs]
        points = torch.cat(cells) if cells else torch.eye(3)
        points = points[(points != 0).any(dim=1)][:20000]
    mean = points.mean(dim=0)
    _, _, v = torch.linalg.svd(points - mean, full_matrices=False)
    comps = v[:3]
    proj = (points - mean) @ comps.T
    return PcaBasis(mean, comps, proj.min(dim=0).values, proj.max(dim=0).values)


def query_colors(queries: list[str]) -> np.ndarray:
    """(Q, 3) in [0, 1]: a query named like a taxonomy class takes its colour."""
    import matplotlib

    from ..taxonomy import Taxonomy, normalise_term

    tax = Taxonomy.load("carla")
    by_name = {normalise_term(c.name): c.color for c in tax.classes}
    fallback = matplotlib.colormaps["tab10"]
    out = []
    for k, q in enumerate(queries):
        color = by_name.get(normalise_term(q))
        out.append(np.array(color) / 255 if color is not None else np.array(fallback(k)[:3]))
    return np.stack(out)


def paint_order(inputs) -> list[int]:
    """Query indices from the broadest to the most specific: by how many training cells
    were members (thresholds.json `observed_cells`); between equals the earlier query last."""
    observed = inputs.thresholds.observed_cells
    counts = [observed.get(q, {}).get("members", 0) for q in inputs.queries.names]
    return sorted(range(len(counts)), key=lambda k: (-counts[k], -k))


def inference_map(dense: torch.Tensor, inputs) -> np.ndarray:
    """(H, W) index of the query each cell is shown as (-1: none), by sufficient similarity.

    A cell can be a member of several queries; the most specific one is shown (the queries
    are painted in `paint_order`, the last one painted wins).
    """
    q_emb = inputs.queries.embeddings
    tau = inputs.queries.tau
    member = torch.einsum("dhw,qd->qhw", dense.float(), q_emb) > tau[:, None, None]
    label = torch.full(dense.shape[1:], -1, dtype=torch.int64)
    for k in paint_order(inputs):
        label[member[k]] = k
    return label.numpy()


def _label_rgb(label: np.ndarray, colors: np.ndarray, observed: np.ndarray) -> np.ndarray:
    rgb = np.where(label[..., None] >= 0, colors[np.maximum(label, 0)], 0.85)
    rgb[~observed] = 1.0
    return rgb


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_curves(path: Path, split: str, res: dict, results: dict) -> None:
    """Best-of-n IoU against n per query and mIoU, All and Unobs.; baselines as flat lines."""
    plt = _plt()
    n_values = results["n_values"]
    names = [*results["queries"], "mIoU"]
    cols = 4
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), dpi=100, squeeze=False)
    methods = res["methods"]
    for ax, q in zip(axes.flat, names, strict=False):
        for mask, ls in (("all", "-"), ("unobs", "--")):
            for m, color in (
                (results["model"], "tab:blue"),
                ("present", "tab:gray"),
                ("nearest", "tab:orange"),
            ):
                if m not in methods:
                    continue
                vals = methods[m]["miou" if q == "mIoU" else "iou"]
                vals = vals[mask] if q == "mIoU" else vals[q][mask]
                y = [np.nan if v is None else v for v in vals]
                label = f"{m} {'All' if mask == 'all' else 'Unobs.'}"
                marker = "o" if m == results["model"] else None
                ax.plot(n_values, y, ls=ls, color=color, marker=marker, ms=3, label=label)
        ax.set_xscale("log", base=2)
        ax.set_xticks(n_values, [str(n) for n in n_values])
        ax.set_title(q, fontsize=10)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(names) :]:
        ax.axis("off")
    axes.flat[0].set_ylabel("IoU (%)")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower right", fontsize=8, ncol=2)
    fig.suptitle(f"{split}: best-of-n IoU, model {results['model']!r}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_qualitative(
    path: Path, split: str, examples: list[dict], basis: PcaBasis, inputs, results: dict
) -> None:
    """The paper's Figure 5: x, a sample x̂*, its sufficient-similarity inference, x*, and the
    inference of x* for comparison; embeddings shown by PCA projection."""
    plt = _plt()
    colors = query_colors(inputs.queries.names)
    model = results["model"]
    has_model = model in examples[0]
    cols = ["x (present)", "x̂* (a sample)", "inference of x̂*", "x* (future)", "inference of x*"]
    if not has_model:
        cols = ["x (present)", "x* (future)", "inference of x*"]
    fig, axes = plt.subplots(
        len(examples),
        len(cols),
        figsize=(2.4 * len(cols), 2.4 * len(examples) + 0.6),
        dpi=100,
        squeeze=False,
    )
    for r, ex in enumerate(examples):
        future_seen = (ex["future"] != 0).any(dim=0).numpy()
        images = [basis.rgb(ex["present"])]
        if has_model:
            sample = ex[model]
            everywhere = np.ones_like(future_seen)
            images += [
                basis.rgb(sample),
                _label_rgb(inference_map(sample, inputs), colors, everywhere),
            ]
        images += [
            basis.rgb(ex["future"]),
            _label_rgb(inference_map(ex["future"], inputs), colors, future_seen),
        ]
        for c, img in enumerate(images):
            ax = axes[r, c]
            ax.imshow(img, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(cols[c], fontsize=9)
    from matplotlib.patches import Patch

    handles = [Patch(color=colors[k], label=q) for k, q in enumerate(inputs.queries.names)]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8)
    fig.suptitle(f"{split}: conditional samples (white: unobserved)", fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 0.97))
    fig.savefig(path)
    plt.close(fig)


def write_unconditional(path: Path, maps: torch.Tensor, basis: PcaBasis) -> None:
    """The paper's Figure 6: maps generated from the prior, by PCA projection."""
    plt = _plt()
    n = len(maps)
    cols = min(4, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(2.4 * cols, 2.4 * rows + 0.3), dpi=100, squeeze=False
    )
    for ax in axes.flat:
        ax.axis("off")
    for ax, m in zip(axes.flat, maps, strict=False):
        ax.imshow(basis.rgb(m), interpolation="nearest")
    fig.suptitle("unconditional samples from the prior (temperature 0.8)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
