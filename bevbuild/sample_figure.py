"""One sample of a dataset drawn as a PNG (`bevbuild show`): x and x* as PCA-RGB images of
their cell embeddings (`bevbuild.pca_colours`), in class colours, and optionally the cells
sufficiently similar to a query (τ from the workspace's thresholds.json).

Every panel has metre axes (from the grid centre, heading up) and the sensor where the
sample's augmentation put it; each column has its key below it: the PCA colour of each
class's h*, the class colours, the query's colours; unobserved cells are
`plotting.UNOBSERVED` throughout."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .plotting import UNOBSERVED, grid_extent

# The binary query panel: members and observed non-members (viridis' two ends).
MEMBER = (0.993, 0.906, 0.144)
NON_MEMBER = (0.267, 0.005, 0.329)


def majority_classes(counts_or_emb, table, counts: bool) -> np.ndarray:
    """(H, W) row of each cell's majority class (counts) or most similar h* (dense); -1
    where unobserved."""
    if counts:
        seen = counts_or_emb.sum(-1) > 0
        cls = counts_or_emb.argmax(-1)
    else:
        seen = np.linalg.norm(counts_or_emb, axis=-1) > 0
        cls = (counts_or_emb @ table.T).argmax(-1)
    return np.where(seen, cls, -1)


def class_image(classes: np.ndarray, colors) -> np.ndarray:
    """(H, W, 3) image of `majority_classes` in class colours, unobserved `UNOBSERVED`."""
    img = np.asarray(colors, float)[np.maximum(classes, 0)] / 255.0
    img[classes < 0] = UNOBSERVED
    return img


def sensor_pose(augmentation, span_m: float) -> tuple[float, float, float, float]:
    """Where the sensor is in an augmented map, in the metres of `plotting.grid_extent`:
    (right, ahead) of the grid centre and its heading as a unit vector (d_right, d_ahead).
    Before augmentation the sensor sits at the centre facing up; the copy's transform
    (bevbuild.accumulate.augment: rotation, translation, zoom, warp) moves both."""
    from .accumulate.augment import apply_xy

    step = 1e-3 * span_m
    x, y = apply_xy(np.array([0.0, step]), np.array([0.0, 0.0]), augmentation, span_m)
    dx, dy = x[1] - x[0], y[1] - y[0]
    norm = float(np.hypot(dx, dy)) or 1.0
    return float(-y[0]), float(x[0]), float(-dy / norm), float(dx / norm)  # ego y is left


def augmentation_note(info: dict) -> str:
    """The sample's copy in words: original, or how its augmentation moved the map."""
    from .accumulate.augment import is_identity

    aug = np.asarray(info["augmentation"], float)
    if is_identity(aug):
        return f"copy {info['copy']}, not augmented: the sensor at the centre, heading up"
    rot, tx, ty, zoom, wx, wy = aug
    return (
        f"augmented copy {info['copy']}: rotated {np.degrees(rot):+.0f}°, shifted"
        f" ({tx:+.1f}, {ty:+.1f}) m, zoom {zoom:.2f}, warp ({wx:+.1f}, {wy:+.1f}) m;"
        " the sensor drawn where it moved"
    )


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


def cosine_range(sims: list[np.ndarray]) -> tuple[float, float]:
    """The colour range of a cosine map: the 1st-99th percentile of its observed cells (a
    range of ±1 would show every cell alike: sentence embeddings sit in a narrow band)."""
    values = np.concatenate([s[np.isfinite(s)] for s in sims])
    if values.size == 0:
        return -1.0, 1.0
    lo, hi = np.percentile(values, [1, 99])
    return (float(lo), float(hi)) if hi > lo else (float(lo) - 1e-3, float(lo) + 1e-3)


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


def _classes_of(store, table, plt):
    """(names, colours 0-255) of the dataset's classes: the taxonomy's where it matches."""
    tax = dataset_taxonomy(store)
    if tax is not None and len(tax) == len(table):
        return tax.names, tax.colors
    names = list(store.attrs.get("class_names") or [f"class {i}" for i in range(len(table))])
    colors = (plt.get_cmap("tab20")(np.arange(len(table)) % 20)[:, :3] * 255).astype(np.uint8)
    return names, colors


def render(store, index: int, out: Path, query: str | None, ws) -> Path:
    """Write the figure of sample `index` of `store` to `out`."""
    from .atomic import atomic_file
    from .plotting import pyplot

    fig = figure(store, index, query, ws)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(out, "wb") as f:
        fig.savefig(f, format="png", dpi=110, bbox_inches="tight", pad_inches=0.15)
    pyplot().close(fig)
    return out


@dataclass(frozen=True)
class Sample:
    """What the figure of one sample draws: its maps, classes and where the sensor is."""

    present: np.ndarray  # (H, W, D) cell embeddings
    future: np.ndarray
    classes: list[np.ndarray]  # `majority_classes` of x and x*
    shown: np.ndarray  # rows of the classes either map shows, most frequent first
    names: list[str]
    colors: np.ndarray  # (C, 3) 0-255
    table: np.ndarray  # (C, D)
    info: dict
    extent: tuple[float, float, float, float]
    side_m: float


def read_sample(store, index: int, plt) -> Sample:
    table = store.embedding_table.astype(np.float32)
    present, future = store.embeddings(index)
    names, colors = _classes_of(store, table, plt)
    if store.mode == "counts":
        classes = [majority_classes(c, table, True) for c in store.counts(index)]
    else:
        classes = [majority_classes(m, table, False) for m in (present, future)]
    freq = np.bincount(np.concatenate([c[c >= 0] for c in classes]), minlength=len(table))
    shown = np.argsort(-freq, kind="stable")[: int((freq > 0).sum())]
    side = store.grid_size * store.resolution_m
    extent = grid_extent(store.grid_size, store.resolution_m)
    info = store.sample_info(index)
    return Sample(present, future, classes, shown, names, colors, table, info, extent, side)


def figure(store, index: int, query: str | None, ws):
    """The matplotlib figure of sample `index` of `store` (with `query`'s panels)."""
    from .pca_colours import pca_fit, pca_rgb
    from .plotting import draw_sensor, pyplot, sensor_handle

    plt = pyplot()
    s = read_sample(store, index, plt)
    basis = pca_fit([s.present, s.future])
    rgb = pca_rgb(s.present, s.future, basis)
    cols = 3 if query else 2
    width = 3.9 * cols + (0.6 if query else 0)
    fig, axes = plt.subplots(2, cols, figsize=(width, 9.0), squeeze=False, layout="constrained")
    for r, title in enumerate(("x (past→present)", "x* (past→future)")):
        axes[r, 0].imshow(rgb[r], interpolation="nearest", extent=s.extent)
        axes[r, 0].set_title(f"{title}: PCA-RGB", fontsize=10)
        image = class_image(s.classes[r], s.colors)
        axes[r, 1].imshow(image, interpolation="nearest", extent=s.extent)
        axes[r, 1].set_title(f"{title}: classes", fontsize=10)
    _metre_axes(axes, s.extent)
    _draw_keys(axes, s, basis, store.mode)
    if query:
        _draw_query(fig, axes[:, 2], s, store, query, ws, plt)
    pose = sensor_pose(s.info["augmentation"], s.side_m)
    for ax in axes.flat:
        draw_sensor(ax, pose, s.side_m)
    fig.legend(handles=[sensor_handle()], loc="outside upper right", fontsize=8, frameon=False)
    fig.suptitle(
        f"{store.path.name} #{index}: {s.info['sequence']} frame {s.info['frame']};"
        f" {store.grid_size}×{store.grid_size} cells of {store.resolution_m:g} m"
        f" ({s.side_m:g} m square)\n{augmentation_note(s.info)}",
        fontsize=9,
    )
    return fig


def _metre_axes(axes, extent) -> None:
    """Every panel in metres from the grid centre; tick labels on the outer ones."""
    for (r, c), ax in np.ndenumerate(axes):
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.tick_params(labelsize=7, labelleft=c == 0, labelbottom=r == axes.shape[0] - 1)
    for ax in axes[:, 0]:
        ax.set_ylabel("m ahead of the grid centre", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("m right of the grid centre", fontsize=8)


def _draw_keys(axes, s: Sample, basis, mode: str) -> None:
    """The keys of the PCA and class columns: the classes either map shows."""
    from .pca_colours import class_key
    from .plotting import swatches

    unobserved = swatches([UNOBSERVED], ["unobserved"])
    colors, names = class_key(basis, s.table, s.names, np.isin(np.arange(len(s.table)), s.shown))
    order = {n: k for k, n in enumerate(s.names[i] for i in s.shown)}
    key = sorted(zip(colors, names, strict=True), key=lambda cn: order[cn[1]])
    _column_key(axes[1, 0], "PCA colour of each class's h*",
                swatches([c for c, _ in key], [n for _, n in key]) + unobserved)  # fmt: skip
    class_colors = [tuple(np.asarray(s.colors[i], float) / 255) for i in s.shown]
    by = "majority class of the cell's points" if mode == "counts" else "most similar h*"
    _column_key(axes[1, 1], by,
                swatches(class_colors, [s.names[i] for i in s.shown]) + unobserved)  # fmt: skip


def _draw_query(fig, column, s: Sample, store, query: str, ws, plt) -> None:
    """The query's column: cos > τ where the workspace has τ, else the cosine map over its
    cells' 1st-99th percentile with a colour bar."""
    from .plotting import swatches

    e_q = query_taxonomy(store).query_embedding(query).astype(np.float32)
    tau, note = query_threshold(ws, query, store.attrs.get("embedding_model", ""))
    sims = []
    for emb in (s.present, s.future):
        seen = np.linalg.norm(emb, axis=-1) > 0
        sims.append(np.where(seen, emb @ e_q, np.nan))
    lo, hi = cosine_range(sims)
    cmap = plt.get_cmap("viridis").with_extremes(bad=UNOBSERVED)
    for ax, sim, title in zip(column, sims, ("x (past→present)", "x* (past→future)"), strict=True):
        if tau is not None:
            shown = np.full((*sim.shape, 3), UNOBSERVED)
            seen = np.isfinite(sim)
            shown[seen & (sim > tau)] = MEMBER
            shown[seen & ~(sim > tau)] = NON_MEMBER
            ax.imshow(shown, interpolation="nearest", extent=s.extent)
            ax.set_title(f"{title}: {query!r}, cos > τ", fontsize=10)
        else:
            image = ax.imshow(sim, cmap=cmap, vmin=lo, vmax=hi, interpolation="nearest",
                              extent=s.extent)  # fmt: skip
            ax.set_title(f"{title}: cos to {query!r}", fontsize=10)
    if tau is not None:
        labels = [f"cos > τ: {query!r}", "cos ≤ τ", "unobserved"]
        _column_key(column[1], note, swatches([MEMBER, NON_MEMBER, UNOBSERVED], labels))
        return
    bar = fig.colorbar(image, ax=list(column), location="right", shrink=0.6)
    bar.set_label(f"cos to {query!r} (range: 1st–99th percentile of observed cells)",
                  fontsize=8)  # fmt: skip
    bar.ax.tick_params(labelsize=7)
    _column_key(column[1], f"{note}; white: unobserved", [])


def _column_key(ax, title: str, handles: list) -> None:
    """A key below the bottom panel of a column: what the colours above it mean."""
    ax.legend(
        handles=handles, title=title, title_fontsize=8, fontsize=7, ncol=2,
        loc="upper center", bbox_to_anchor=(0.5, -0.16), frameon=False,
        handlelength=1.2, columnspacing=1.0,
    )  # fmt: skip
