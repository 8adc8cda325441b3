"""The benchmark's figures: best-of-n curves per split, the paper's Figure 5 (conditional
samples and their sufficient-similarity inference) and Figure 6 (maps from the prior);
embeddings are shown by one PCA basis per report (`bevbuild.pca_colours`)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from ..pca_colours import PcaBasis, class_key
from ..plotting import NO_QUERY, UNOBSERVED, pyplot, scale_bar, swatches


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
    rgb = np.where(label[..., None] >= 0, colors[np.maximum(label, 0)], NO_QUERY)
    rgb[~observed] = UNOBSERVED
    return rgb


def overlap_note(inputs) -> str:
    """Which query an inference map shows where a cell is a member of several: the last one
    painted (`paint_order`), named in order of precedence."""
    names = inputs.queries.names
    if len(names) < 2:
        return ""
    ranked = [names[k] for k in reversed(paint_order(inputs))]
    return "; where queries overlap the first wins: " + " > ".join(ranked)


def report_classes(inputs, basis: PcaBasis) -> list[str] | None:
    """The class names of the table the report's PCA basis was fit on (from the taxonomy the
    thresholds were fit with); None where they cannot be told (a dense dataset's basis)."""
    from ..errors import BevbuildError
    from ..taxonomy import Taxonomy

    if basis.table is None:
        return None
    try:
        tax = Taxonomy.load(getattr(inputs.thresholds, "taxonomy", None) or "carla")
    except BevbuildError:
        return None
    return tax.names if len(tax) == len(basis.table) else None


def pca_key(basis: PcaBasis, names: list[str] | None, maps: list[torch.Tensor]) -> list:
    """Legend handles of the PCA colours: each class that is the nearest h* of at least 1 %
    of the observed cells of `maps` ((D, H, W) each), in its h*'s colour."""
    if names is None or not maps:
        return []
    table = basis.table.float()
    counts = torch.zeros(len(table), dtype=torch.int64)
    for m in maps:
        cells = m.float().flatten(1).T
        cells = cells[(cells != 0).any(dim=1)]
        if len(cells):
            counts += torch.bincount((cells @ table.T).argmax(dim=1), minlength=len(table))
    shown = (counts >= max(1, 0.01 * counts.sum())).numpy()
    colors, labels = class_key(basis, table.numpy(), names, shown)
    by_count = sorted(zip(labels, colors, strict=True), key=lambda lc: -counts[names.index(lc[0])])
    return swatches([c for _, c in by_count], [n for n, _ in by_count])


def grid_side_m(inputs, split: str | None = None) -> float | None:
    """The side in metres of the grid of `split` (or any evaluation split)."""
    from ..dataset import open_dataset

    paths = [inputs.splits[split]] if split in inputs.splits else list(inputs.splits.values())
    try:
        store = open_dataset(paths[0])
        return store.grid_size * store.resolution_m
    except Exception:  # a figure without a scale bar rather than no report
        return None


def write_curves(path: Path, split: str, res: dict, results: dict) -> None:
    """Best-of-n IoU against n per query and mIoU, All and Unobs.; baselines as flat lines."""
    plt = pyplot()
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
                ("jitter", "tab:green"),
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
    inference of x* for comparison; embeddings shown by PCA projection. Keys below: the
    queries' colours and which wins where they overlap, and the PCA colour of each class."""
    plt = pyplot()
    colors = query_colors(inputs.queries.names)
    model = results["model"]
    has_model = model in examples[0]
    cols = ["x (present)", "x̂* (a sample)", "inference of x̂*", "x* (future)", "inference of x*"]
    if not has_model:
        cols = ["x (present)", "x* (future)", "inference of x*"]
    height = 2.4 * len(examples) + 0.4
    keys = 1.3  # inches below the panels for the two keys
    fig, axes = plt.subplots(
        len(examples),
        len(cols),
        figsize=(2.4 * len(cols), height + keys),
        dpi=100,
        squeeze=False,
    )
    side = grid_side_m(inputs, split)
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
        if side is not None:
            scale_bar(axes[r, 0], img.shape[0], side / img.shape[0])
    fig.suptitle(f"{split}: conditional samples", fontsize=10)
    bottom = keys / (height + keys)
    fig.tight_layout(rect=(0, bottom, 1, 1 - 0.3 / (height + keys)))
    queries = swatches(list(colors), inputs.queries.names)
    queries += swatches([NO_QUERY, UNOBSERVED], ["observed, no query", "unobserved"])
    fig.legend(handles=queries, loc="upper center", bbox_to_anchor=(0.5, bottom),
               ncol=min(len(queries), 8), fontsize=8, title_fontsize=8, frameon=False,
               title="inference: the cells sufficiently similar to each query"
               + overlap_note(inputs))  # fmt: skip
    key = pca_key(basis, report_classes(inputs, basis), [ex["future"] for ex in examples])
    if key:
        key += swatches([UNOBSERVED], ["unobserved"])
        fig.legend(handles=key, loc="upper center", bbox_to_anchor=(0.5, bottom * 0.5),
                   ncol=min(len(key), 8), fontsize=8, title_fontsize=8, frameon=False,
                   title="PCA-RGB: the colour of each class's h* (the report's one basis)",
                   )  # fmt: skip
    fig.savefig(path, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)


def write_unconditional(
    path: Path, maps: torch.Tensor, basis: PcaBasis, inputs=None, temperature: float = 0.8
) -> None:
    """The paper's Figure 6: maps generated from the prior, by PCA projection, with the key
    of the PCA colours and a scale bar where `inputs` tells the classes and the grid."""
    plt = pyplot()
    n = len(maps)
    cols = min(4, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(2.4 * cols, 2.4 * rows + 1.0), dpi=100, squeeze=False,
        layout="constrained",
    )  # fmt: skip
    for ax in axes.flat:
        ax.axis("off")
    side = grid_side_m(inputs) if inputs is not None else None
    for k, (ax, m) in enumerate(zip(axes.flat, maps, strict=False)):
        ax.imshow(basis.rgb(m), interpolation="nearest")
        if side is not None and k == 0:
            scale_bar(ax, m.shape[-1], side / m.shape[-1])
    names = report_classes(inputs, basis) if inputs is not None else None
    key = pca_key(basis, names, list(maps))
    if key:
        fig.legend(handles=key, loc="outside lower center", ncol=min(len(key), 6), fontsize=8,
                   title="PCA-RGB: the colour of each class's h* (the report's basis)",
                   title_fontsize=8, frameon=False)  # fmt: skip
    fig.suptitle(f"unconditional samples from the prior (temperature {temperature:g})",
                 fontsize=10)  # fmt: skip
    fig.savefig(path, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)


METHOD_COLORS = {"present": "tab:gray", "nearest": "tab:orange", "jitter": "tab:green"}


def write_reliability(path: Path, split: str, res: dict, results: dict) -> None:
    """Reliability diagrams (protocol 3): per mask, the observed frequency of membership
    against p, the fraction of a method's draws that are members, in 10 equal-width bins of
    p (p = 1 its own point), pooled over the present queries; the diagonal is a calibrated
    sampler, a marker's area the bin's share of cells. A deterministic method has p in {0, 1}
    only."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 4.2), dpi=100)
    model = results["model"]
    methods = res["methods"]
    for ax, (mask, label) in zip(axes, (("all", "All"), ("unobs", "Unobs.")), strict=True):
        ax.plot([0, 1], [0, 1], color="black", lw=0.8, ls=":", label="calibrated")
        for name, method in methods.items():
            rel = ((method.get("sample_set") or {}).get(mask) or {}).get("reliability")
            if not rel:
                continue
            cells = np.asarray(rel["cells"], float)
            if cells.sum() == 0:
                continue
            keep = cells > 0
            conf = np.asarray([np.nan if v is None else v for v in rel["confidence"]])[keep]
            freq = np.asarray([np.nan if v is None else v for v in rel["frequency"]])[keep]
            size = 8 + 400 * cells[keep] / cells.sum()
            color = "tab:blue" if name == model else METHOD_COLORS.get(name, "tab:purple")
            ece = method["sample_set"][mask].get("ece")
            tag = f"{name} (ECE {ece:.3f})" if ece is not None else name
            ax.plot(conf, freq, color=color, lw=1.2, alpha=0.8, label=tag)
            ax.scatter(conf, freq, s=size, color=color, alpha=0.5, edgecolor="none")
        ax.set_xlim(-0.02, 1.02)
        ax.set_ylim(-0.02, 1.02)
        ax.set_aspect("equal")
        ax.set_xlabel("p: fraction of draws that are members")
        ax.set_ylabel("observed frequency of membership")
        ax.set_title(f"{label} cells", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(
        f"{split}: calibration of the draws (pooled over queries; marker area = share of cells)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
