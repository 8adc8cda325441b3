"""`bevbuild show DATASET --index I`: one sample as a PNG (x and x*, as the paper shows them)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from . import PipelineOpt, WorkspaceOpt, resolve

ORDER = 75


def class_image(counts_or_emb, table, colors, counts: bool):
    """(H, W, 3) image of each cell's majority class (counts) or most similar h* (dense)."""
    import numpy as np

    if counts:
        seen = counts_or_emb.sum(-1) > 0
        cls = counts_or_emb.argmax(-1)
    else:
        seen = np.linalg.norm(counts_or_emb, axis=-1) > 0
        cls = (counts_or_emb @ table.T).argmax(-1)
    img = colors[cls].astype(float) / 255.0
    img[~seen] = 0.0
    return img


def _threshold(ws, query: str, model: str) -> tuple[float | None, str]:
    from ..thresholds_file import read_thresholds

    if not ws.thresholds.is_file():
        return None, f"no thresholds ({ws.thresholds} missing; run `bevbuild fit-thresholds`)"
    data = read_thresholds(ws.thresholds)  # an invalid file is a one-line error
    if data.embedding_model not in (None, model):
        return None, f"thresholds are for {data.embedding_model}, not {model}"
    tau = data.tau(query)
    if tau is not None:
        return tau, f"τ = {tau:.3f}"
    return None, f"no τ for {query!r} in {ws.thresholds}"


def render(store, index: int, out: Path, query: str | None, ws) -> Path:
    """Write the figure of sample `index` of `store` to `out`."""
    import numpy as np

    from ..atomic import atomic_file
    from ..errors import BevbuildError
    from ..pca_colours import pca_rgb
    from ..plotting import pyplot
    from ..taxonomy import Taxonomy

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
        tau, q_note = _threshold(ws, query, attrs.get("embedding_model", ""))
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


def register(app: typer.Typer) -> None:
    @app.command(rich_help_panel="Inspect")
    def show(
        ctx: typer.Context,
        dataset: Annotated[Path, typer.Argument(help="A dataset, e.g. workspace/bev/train.zarr.")],
        index: Annotated[int, typer.Option("--index", "-i", help="Sample index.")] = 0,
        query: Annotated[
            str | None,
            typer.Option("--query", "-q", help="Also show sufficient similarity to this text."),
        ] = None,
        out: Annotated[
            Path | None,
            typer.Option(
                "--out", "-o", help="PNG path (default WORKSPACE/figures/<split>-<i>.png)."
            ),
        ] = None,
        workspace: WorkspaceOpt = None,
        pipeline: PipelineOpt = None,
    ) -> None:
        """Draw one sample of a dataset as a PNG: x and x*, as the paper's figures show them.

        PCA-RGB images of the cell embeddings, the cells in class colours, and with
        [bold]--query[/bold] the cells sufficiently similar to it (τ from
        WORKSPACE/thresholds.json).

        [bold]Examples[/bold]

          bevbuild show workspace/bev/train.zarr --index 0
          bevbuild show workspace/bev/urban.zarr -i 12 --query road
          bevbuild show workspace/bev/urban.zarr -i 3 -q "zebra crossing" -o crossing.png
        """
        from ..dataset import open_dataset
        from ..errors import BevbuildError
        from ..lock import check_writable

        ws, _ = resolve(ctx, workspace, pipeline)
        store = open_dataset(dataset)
        if not -len(store) <= index < len(store):
            raise BevbuildError(
                f"index {index} out of range (the dataset has {len(store)} samples)", dataset
            )
        index %= len(store)
        target = out or ws.figures / f"{dataset.stem}-{index}.png"
        if target.is_dir():
            raise BevbuildError("is a folder; give the PNG's path (--out FILE.png)", target)
        check_writable(target.parent)  # before the drawing: one line, not a traceback
        written = render(store, index, target, query, ws)
        typer.echo(f"{written}")
