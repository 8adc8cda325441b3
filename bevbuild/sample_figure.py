"""One sample of a dataset drawn as a PNG (`bevbuild show`): x and x* as PCA-RGB images of
their cell embeddings (`bevbuild.pca_colours`), in class colours, and optionally the cells
sufficiently similar to a query (τ from the workspace's thresholds.json)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def class_image(counts_or_emb, table, colors, counts: bool):
    """(H, W, 3) image of each cell's majority class (counts) or most similar h* (dense)."""
    if counts:
        seen = counts_or_emb.sum(-1) > 0
        cls = counts_or_emb.argmax(-1)
    else:
        seen = np.linalg.norm(counts_or_emb, axis=-1) > 0
        cls = (counts_or_emb @ table.T).argmax(-1)
    img = colors[cls].astype(float) / 255.0
    img[~seen] = 0.0
    return img


def query_threshold(ws, query: str, model: str) -> tuple[float | None, str]:
    """τ of `query` from the workspace's thresholds (None when there is none for the
    embedding model) and the note the figure shows about it."""
    from .thresholds_file import read_thresholds

    if not ws.thresholds.is_file():
        return None, f"no thresholds ({ws.thresholds} missing; run `bevbuild fit-thresholds`)"
    data = read_thresholds(ws.thresholds)  # an invalid file is a one-line error
    if data.embedding_model not in (None, model):
        return None, f"thresholds are for {data.embedding_model}, not {model}"
    tau = data.tau(query)
    if tau is not None:
        return tau, f"τ = {tau:.3f}"
    return None, f"no τ for {query!r} in {ws.thresholds}"


def dataset_taxonomy(store):
    """The taxonomy a dataset was built with (None when it is not installed here)."""
    from .errors import BevbuildError
    from .taxonomy import Taxonomy

    try:
        return Taxonomy.load(store.attrs["taxonomy"])
    except (BevbuildError, KeyError):
        return None


def query_taxonomy(store):
    """The taxonomy that embeds a query as the dataset's cells were embedded; else an error."""
    from .errors import BevbuildError

    tax, attrs = dataset_taxonomy(store), store.attrs
    if tax is None or tax.embedding_model != attrs.get("embedding_model"):
        raise BevbuildError(
            f"cannot embed a query with {attrs.get('embedding_model')!r}: taxonomy "
            f"{attrs.get('taxonomy')!r} with those embeddings is not installed",
            store.path,
        )
    return tax


def render(store, index: int, out: Path, query: str | None, ws) -> Path:
    """Write the figure of sample `index` of `store` to `out`."""
    from .atomic import atomic_file
    from .errors import BevbuildError
    from .pca_colours import pca_rgb
    from .plotting import pyplot
    from .taxonomy import Taxonomy

    plt = pyplot()

    attrs = store.attrs
    table = store.embedding_table.astype(np.float32)
    present, future = store.embeddings(index)
    info = store.sample_info(index)
    tax = None
    try:
        tax = Taxonomy.load(attrs["taxonomy"])
    except BevbuildError:
        pass
    if tax is not None and len(tax) == len(table):
        colors = tax.colors
    else:
        colors = (plt.get_cmap("tab20")(np.arange(len(table)) % 20)[:, :3] * 255).astype(np.uint8)
    if store.mode == "counts":
        cp, cf = store.counts(index)
        classes = [class_image(cp, table, colors, True), class_image(cf, table, colors, True)]
    else:
        classes = [class_image(m, table, colors, False) for m in (present, future)]
    rgb = pca_rgb(present, future)

    cols = 3 if query else 2
    fig, axes = plt.subplots(2, cols, figsize=(4.2 * cols, 8.4), squeeze=False)
    extent_note = f"{store.grid_size}×{store.grid_size} cells, {store.resolution_m:g} m"
    rows = [
        ("x (past→present)", present, rgb[0], classes[0]),
        ("x* (past→future)", future, rgb[1], classes[1]),
    ]
    q_note = ""
    if query:
        if tax is None or tax.embedding_model != attrs.get("embedding_model"):
            raise BevbuildError(
                f"cannot embed {query!r} with {attrs.get('embedding_model')!r}: taxonomy "
                f"{attrs.get('taxonomy')!r} with those embeddings is not installed",
                store.path,
            )
        e_q = tax.query_embedding(query).astype(np.float32)
        tau, q_note = query_threshold(ws, query, attrs.get("embedding_model", ""))
    for r, (title, emb, img, cls) in enumerate(rows):
        axes[r, 0].imshow(img, interpolation="nearest")
        axes[r, 0].set_title(f"{title}: PCA-RGB")
        axes[r, 1].imshow(cls, interpolation="nearest")
        axes[r, 1].set_title(f"{title}: classes")
        if query:
            seen = np.linalg.norm(emb, axis=-1) > 0
            sim = emb @ e_q
            if tau is not None:
                shown = np.where(seen, (sim > tau).astype(float), np.nan)
                axes[r, 2].imshow(shown, cmap="viridis", vmin=0, vmax=1, interpolation="nearest")
                axes[r, 2].set_title(f"{title}: {query!r} (cos > τ)")
            else:
                shown = np.where(seen, sim, np.nan)
                im = axes[r, 2].imshow(
                    shown, cmap="viridis", vmin=-1, vmax=1, interpolation="nearest"
                )
                axes[r, 2].set_title(f"{title}: cos to {query!r}")
                fig.colorbar(im, ax=axes[r, 2], fraction=0.046)
        for ax in axes[r]:
            ax.set_facecolor("black")
            c = store.grid_size / 2 - 0.5
            ax.plot([c], [c], marker="^", color="red", markersize=6)
            ax.set_xticks([])
            ax.set_yticks([])
    aug = ", ".join(f"{v:.2f}" for v in info["augmentation"])
    fig.suptitle(
        f"{store.path.name} #{index}: {info['sequence']} frame {info['frame']}, copy "
        f"{info['copy']} [{aug}]; {extent_note}" + (f"\n{query!r}: {q_note}" if query else ""),
        fontsize=9,
    )
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(out, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
    return out
