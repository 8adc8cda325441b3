"""The figures a reader looks at: `bevbuild show`'s sample figure and the report's PCA
panels. Every colour has a key, maps have metres, the sensor is where the augmentation put
it (checked against the binning itself), unobserved cells have one colour everywhere, and
a cosine map's colours span its cells, not -1..1."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from fixtures.bench import bench_scene_counts, bench_write_dataset

from bevbuild.accumulate.augment import IDENTITY, augmented_cells, sample_augmentations
from bevbuild.benchmark import figures as report_figures
from bevbuild.benchmark.inputs import Queries
from bevbuild.dataset import open_dataset
from bevbuild.pca_colours import class_key, pca_basis, pca_fit, pca_rgb
from bevbuild.plotting import UNOBSERVED, grid_extent, pyplot
from bevbuild.recipe import AugmentConfig
from bevbuild.sample_figure import (
    augmentation_note,
    class_image,
    cosine_range,
    figure,
    majority_classes,
    render,
    sensor_pose,
)
from bevbuild.taxonomy import Taxonomy
from bevbuild.workspace import Workspace


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    p, f = bench_scene_counts(3, 24, seed=3)
    path = bench_write_dataset(tmp_path_factory.mktemp("fig") / "urban.zarr", p, f, split="urban")
    return open_dataset(path)


def _cell_centre(cell: int, grid: int, res: float) -> tuple[float, float]:
    """(right, ahead) metres of a flat cell index's centre, in `grid_extent`'s frame."""
    i, j = divmod(cell, grid)
    return (j - grid / 2 + 0.5) * res, (grid / 2 - i - 0.5) * res


def test_the_sensor_is_drawn_where_the_binning_puts_it():
    """The ego origin and a point ahead of it, binned by the augmentation's own hot path,
    land in the cells of the drawn position and along the drawn heading."""
    grid, res = 256, 0.25
    span = grid * res
    rng = np.random.default_rng(0)
    params = sample_augmentations(rng, 20, AugmentConfig(), span)
    for aug in [IDENTITY, *params]:
        right, ahead, d_right, d_ahead = sensor_pose(aug, span)
        (origin,) = augmented_cells(np.zeros(1), np.zeros(1), aug, span, grid, res)
        cx, cy = _cell_centre(int(origin), grid, res)
        assert abs(cx - right) <= res / 2 + 1e-9 and abs(cy - ahead) <= res / 2 + 1e-9
        (front,) = augmented_cells(np.array([4.0]), np.zeros(1), aug, span, grid, res)
        fx, fy = _cell_centre(int(front), grid, res)
        chord = np.array([fx - cx, fy - cy])
        assert chord @ np.array([d_right, d_ahead]) > 0.95 * np.linalg.norm(chord)
    assert sensor_pose(IDENTITY, span) == (0.0, 0.0, 0.0, 1.0)  # centre, heading up


def test_unobserved_cells_have_one_colour_in_show_and_in_the_report(store):
    present, future = store.embeddings(0)
    seen = np.linalg.norm(future, axis=-1) > 0
    assert (~seen).any() and seen.any()
    rgb = pca_rgb(present, future)[1]
    assert (rgb[~seen] == UNOBSERVED).all()
    _, cf = store.counts(0)
    table = store.embedding_table.astype(np.float32)
    classes = majority_classes(cf, table, True)
    colours = Taxonomy.load("carla").colors
    assert (class_image(classes, colours)[~seen] == UNOBSERVED).all()
    basis = pca_basis(torch.from_numpy(table))
    dense = torch.from_numpy(future).permute(2, 0, 1)
    assert (basis.rgb(dense)[~seen] == UNOBSERVED).all()
    label = np.full(seen.shape, -1)
    drawn = report_figures._label_rgb(label, np.zeros((1, 3)), seen)
    assert (drawn[~seen] == UNOBSERVED).all() and (drawn[seen] != UNOBSERVED).any(axis=-1).all()


def test_the_pca_key_gives_each_class_the_colour_its_cells_are_drawn_in(store):
    """A cell of one class's points has that class's h* as its embedding: its colour in the
    PCA panel is the key's colour of the class, in show's basis and in the report's."""
    present, future = store.embeddings(0)
    _, cf = store.counts(0)
    table = store.embedding_table.astype(np.float32)
    names = Taxonomy.load("carla").names
    pure = (cf > 0).sum(-1) == 1
    cls = cf.argmax(-1)
    shown = np.isin(np.arange(len(table)), np.unique(cls[pure]))
    basis = pca_fit([present, future])
    image = pca_rgb(present, future, basis)[1]
    colours, labels = class_key(basis, table, names, shown)
    assert len(labels) >= 4
    for colour, name in zip(colours, labels, strict=True):
        cells = pure & (cls == names.index(name))
        np.testing.assert_allclose(image[cells], np.broadcast_to(colour, image[cells].shape),
                                   atol=1e-5)  # fmt: skip
    report = pca_basis(torch.from_numpy(table))
    drawn = report.rgb(torch.from_numpy(future).permute(2, 0, 1))
    colours, labels = class_key(report, table, names, shown)
    for colour, name in zip(colours, labels, strict=True):
        cells = pure & (cls == names.index(name))
        np.testing.assert_allclose(drawn[cells], np.broadcast_to(colour, drawn[cells].shape),
                                   atol=1e-5)  # fmt: skip


def _legend_labels(ax) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


def test_show_of_a_dense_dataset_keys_the_most_similar_classes(tmp_path):
    p, f = bench_scene_counts(2, 16, seed=4)
    dense = open_dataset(bench_write_dataset(tmp_path / "d.zarr", p, f, mode="dense"))
    fig = figure(dense, 0, None, Workspace(tmp_path / "ws"))
    axes = np.array(fig.axes).reshape(2, 2)
    table = dense.embedding_table.astype(np.float32)
    names = Taxonomy.load("carla").names
    drawn = set()
    for emb in dense.embeddings(0):
        classes = majority_classes(emb, table, False)
        drawn |= {names[c] for c in np.unique(classes[classes >= 0])}
    assert {"road", "sidewalk", "building"} <= drawn
    assert set(_legend_labels(axes[1, 1])) == drawn | {"unobserved"}
    assert axes[1, 1].get_legend().get_title().get_text() == "most similar h*"
    pyplot().close(fig)


def test_show_keys_every_class_colour_and_has_metre_axes(store, tmp_path):
    ws = Workspace(tmp_path / "ws")
    fig = figure(store, 1, None, ws)
    axes = np.array(fig.axes).reshape(2, 2)
    table = store.embedding_table.astype(np.float32)
    names = Taxonomy.load("carla").names
    drawn = set()
    for counts in store.counts(1):
        classes = majority_classes(counts, table, True)
        drawn |= {names[c] for c in np.unique(classes[classes >= 0])}
    assert len(drawn) >= 4
    assert set(_legend_labels(axes[1, 1])) == drawn | {"unobserved"}
    assert set(_legend_labels(axes[1, 0])) == drawn | {"unobserved"}  # the PCA key
    half = store.grid_size * store.resolution_m / 2
    for ax in axes.flat:
        assert ax.get_xlim() == (-half, half) and ax.get_ylim() == (-half, half)
        assert ax.images[0].get_extent() == list(grid_extent(store.grid_size, store.resolution_m))
    assert "m right" in axes[1, 0].get_xlabel() and "m ahead" in axes[1, 0].get_ylabel()
    assert any("sensor" in t.get_text() for leg in fig.legends for t in leg.get_texts())
    pyplot().close(fig)
    out = render(store, 1, tmp_path / "s.png", None, ws)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_cosine_map_spans_its_cells_not_minus_one_to_one(store, tmp_path):
    ws = Workspace(tmp_path / "ws")  # no thresholds: the cosine map
    fig = figure(store, 0, "road", ws)
    cos_panels = [ax for ax in fig.axes if "cos to 'road'" in ax.get_title()]
    assert len(cos_panels) == 2
    lo, hi = cos_panels[0].images[0].get_clim()
    present, future = store.embeddings(0)
    e = Taxonomy.load("carla").query_embedding("road")
    sims = [m[np.linalg.norm(m, axis=-1) > 0] @ e for m in (present, future)]
    values = np.concatenate(sims)
    assert (lo, hi) == pytest.approx(tuple(np.percentile(values, [1, 99])))
    assert (lo, hi) != (-1.0, 1.0) and hi - lo < 1.0
    pyplot().close(fig)
    assert cosine_range([np.array([np.nan, 0.3, 0.3])]) != (-1.0, 1.0)  # a flat map


def test_the_title_says_how_a_copy_was_augmented():
    plain = {"augmentation": IDENTITY, "copy": 0}
    assert "not augmented" in augmentation_note(plain)
    aug = np.array([np.pi / 2, 1.0, -2.0, 1.1, 0.5, 0.0], np.float32)
    note = augmentation_note({"augmentation": aug, "copy": 3})
    assert "copy 3" in note and "rotated +90°" in note and "zoom 1.10" in note
    assert "[" not in note  # not the raw vector


def _inputs(names: list[str], members: dict[str, int]):
    tax = Taxonomy.load("carla")
    emb = torch.from_numpy(np.stack([tax.query_embedding(q) for q in names]).astype(np.float32))
    queries = Queries(names, torch.full((len(names),), 0.5), emb)
    observed = {q: {"members": n, "non_members": 1} for q, n in members.items()}
    thresholds = SimpleNamespace(observed_cells=observed, taxonomy="carla")
    return SimpleNamespace(queries=queries, thresholds=thresholds, splits={})


def test_the_report_names_which_query_wins_where_queries_overlap():
    """overlap_note's order is the inference map's: a road cell (member of road, drivable
    and static) is shown as the first of those the note names."""
    inputs = _inputs(["static", "road", "drivable"], {"static": 90, "road": 40, "drivable": 50})
    note = report_figures.overlap_note(inputs)
    assert note.endswith("the first wins: road > drivable > static")
    assert report_figures.overlap_note(_inputs(["road"], {"road": 1})) == ""  # nothing overlaps
    tax = Taxonomy.load("carla")
    road = torch.from_numpy(tax.embedding_table[tax.names.index("road")])
    cells = road[:, None, None].expand(-1, 2, 2).clone()
    label = report_figures.inference_map(cells, inputs)
    members = [q for q in inputs.queries.names if tax.membership(q)[tax.names.index("road")]]
    assert set(members) == {"static", "road", "drivable"}
    assert (label == inputs.queries.names.index("road")).all()


def test_report_figures_have_keys(tmp_path):
    """write_qualitative and write_unconditional draw a key of the PCA colours (and the
    queries'), with the taxonomy the thresholds were fit with."""
    tax = Taxonomy.load("carla")
    table = torch.from_numpy(tax.embedding_table)
    basis = pca_basis(table)
    p, f = bench_scene_counts(2, 16, seed=5)
    dense = [torch.from_numpy(m.astype(np.float32) @ tax.embedding_table) for m in (p, f)]
    dense = [d / d.norm(dim=-1, keepdim=True).clamp(min=1e-9) for d in dense]
    examples = [{"present": dense[0][k].permute(2, 0, 1), "future": dense[1][k].permute(2, 0, 1)}
                for k in range(2)]  # fmt: skip
    inputs = _inputs(["road", "sidewalk", "static"], {"road": 40, "sidewalk": 10, "static": 90})
    names = report_figures.report_classes(inputs, basis)
    assert names == tax.names
    key = report_figures.pca_key(basis, names, [ex["future"] for ex in examples])
    labels = [h.get_label() for h in key]
    assert {"road", "sidewalk", "building", "vegetation"} <= set(labels)
    results = {"model": "absent"}
    path = tmp_path / "samples.png"
    report_figures.write_qualitative(path, "urban", examples, basis, inputs, results)
    report_figures.write_unconditional(tmp_path / "u.png", dense[1].permute(0, 3, 1, 2), basis,
                                       inputs)  # fmt: skip
    assert path.read_bytes()[:4] == b"\x89PNG" and (tmp_path / "u.png").is_file()
