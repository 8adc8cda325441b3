"""`bevbuild benchmark`: best-of-N scoring of the model and the baselines (paper §5–6).

For every evaluation split and sample, N maps x̂* are drawn from the model given x, and each
draw, x (`present`) and the `nearest` fill of x are scored against x* by the metrics of
`bevbuild.metrics` (definitions: docs/metrics.md). A draw is reduced to its per-query
similarity maps (N, Q, H, W) and its cosine to x* at once, so memory stays at a few maps.

Output `WORKSPACE/reports/<model>/`: results.json (IoU in percent), table.md (the layout of
the paper's Table 1), best-of-n curves, a qualitative figure per split (Figure 5) and
unconditional samples (Figure 6).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .errors import BevbuildError
from .metrics import BestOfNIoU, MeanCosine, best_of_n_values, intersection_union, mean_iou

MODEL_METHOD = "hvae"
BASELINES = ("present", "nearest")
MAP_BUDGET_BYTES = 256 * 2**20  # drawn maps held at once (float32)
LATENCY_MAPS = 2  # samples whose full-map sampling is timed per split


# ---- inputs ---------------------------------------------------------------------------------


def _open_pairs(path: Path, downsample: int):
    """The evaluation dataset as a torch Dataset of (present, future) in its stored mode
    (`counts` when the store has class counts, else `dense`)."""
    from .dataset import BevDataset, open_dataset

    store = open_dataset(path)
    mode = "counts" if store.attrs.get("mode") == "counts" else "dense"
    return BevDataset(path, downsample=downsample, mode=mode)


def _dense(x: torch.Tensor, table: torch.Tensor | None, mode: str) -> torch.Tensor:
    """(B, C|D, H, W) -> (B, D, H, W) unit embeddings (zero where unobserved)."""
    if mode == "counts":
        return torch.einsum("bchw,cd->bdhw", x, table)
    return x


def _query_similarity(maps: torch.Tensor, q_emb: torch.Tensor) -> torch.Tensor:
    """(B, n, D, H, W) maps, (Q, D) queries -> (B, n, Q, H, W) cosines (maps are unit)."""
    b, n, d, h, w = maps.shape
    return torch.matmul(q_emb, maps.reshape(b, n, d, h * w)).reshape(b, n, -1, h, w)


@dataclass
class HeadDraws:
    """n draws held as decoder features and the model's 1x1 head: x̂ = normalise(W h + b).

    Everything the benchmark computes of a draw is linear in x̂ up to its norm, so it is
    scored in the head's `width` channels: q·x̂ = ((qW)·h + q·b) / |y| and
    |y|² = hᵀ(WᵀW)h + 2(Wᵀb)·h + b·b (as the training loss, `model.loss.head_cosine_map`).
    The (n, D, H, W) maps are never formed; `maps` forms them for figures."""

    features: torch.Tensor  # (1, n, width, H, W)
    weight: torch.Tensor  # (D, width)
    bias: torch.Tensor  # (D,)

    def maps(self, count: int | None = None) -> torch.Tensor:
        """(1, count, D, H, W) unit maps of the first `count` draws (all by default)."""
        from .model.loss import NORM_EPS

        h = self.features[0, :count].float()
        y = torch.nn.functional.conv2d(h, self.weight[:, :, None, None].float(), self.bias)
        return torch.nn.functional.normalize(y, dim=1, eps=NORM_EPS)[None]

    def scores(self, q_emb: torch.Tensor, xs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(1, n, Q, H, W) cosines to the queries and (1, n, H, W) cosines to x* (1, D, H, W)."""
        from .model.loss import NORM_EPS

        conv = torch.nn.functional.conv2d
        h = self.features[0].float()  # (n, width, H, W)
        w, b = self.weight.float(), self.bias.float()
        sq = (h * conv(h, (w.t() @ w)[:, :, None, None], 2.0 * (w.t() @ b))).sum(1) + b @ b
        inv = sq.clamp_min(NORM_EPS**2).rsqrt()  # (n, H, W)
        sims = conv(h, (q_emb @ w)[:, :, None, None], q_emb @ b) * inv[:, None]
        target = conv(xs, w.t()[:, :, None, None])  # Wᵀx*: (1, width, H, W)
        cos = ((h * target).sum(1) + torch.einsum("d,bdhw->bhw", b, xs)) * inv
        return sims[None], cos[None]


def _scores(draws, q_emb: torch.Tensor, xs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A method's draws (maps (1, n, D, H, W) or HeadDraws) -> query cosines and cos to x*."""
    if isinstance(draws, HeadDraws):
        return draws.scores(q_emb, xs)
    # (draws * x*).sum over D: einsum is 100x slower here
    return _query_similarity(draws, q_emb), (draws * xs[:, None]).sum(dim=2)


def _first_draw(draws) -> torch.Tensor:
    return (draws.maps(1) if isinstance(draws, HeadDraws) else draws)[0, 0].cpu()


def file_hash(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


@dataclass
class Inputs:
    thresholds: dict
    queries: list[str]
    tau: torch.Tensor  # (Q,)
    query_embeddings: torch.Tensor  # (Q, D)
    splits: dict[str, Path]
    thresholds_hash: str


def _inputs(ws, recipe, queries: list[str]) -> Inputs:
    from .taxonomy import Taxonomy

    if not ws.thresholds.is_file():
        raise BevbuildError("no thresholds; run `bevbuild fit-thresholds`", ws.thresholds)
    try:
        thresholds = json.loads(ws.thresholds.read_text())
    except ValueError as exc:
        raise BevbuildError(
            f"corrupt thresholds ({exc}); rerun `bevbuild fit-thresholds`", ws.thresholds
        ) from None
    missing = [q for q in queries if q not in thresholds.get("queries", {})]
    unfit = {
        q: thresholds.get("skipped", {})[q] for q in missing if q in thresholds.get("skipped", {})
    }
    if unfit:
        q, why = next(iter(unfit.items()))
        raise BevbuildError(
            f"no threshold for {q!r}: fit-thresholds found {why}; benchmark other queries"
            " ([benchmark] queries) or build a dataset that has them",
            ws.thresholds,
        )
    if missing:
        raise BevbuildError(
            f"no threshold for {', '.join(map(repr, missing))}; run `bevbuild fit-thresholds"
            f' --queries "{",".join(queries)}"`',
            ws.thresholds,
        )
    tax = Taxonomy.load(recipe.taxonomy, recipe.embeddings)
    if thresholds.get("embedding_model") not in (None, tax.embedding_model):
        raise BevbuildError(
            f"thresholds were fit on {thresholds['embedding_model']!r} embeddings, the recipe's"
            f" taxonomy uses {tax.embedding_model!r}; rerun `bevbuild fit-thresholds`",
            ws.thresholds,
        )
    names = recipe.benchmark.splits or recipe.eval_splits()
    if not names:
        raise BevbuildError("the recipe has no evaluation split (a split other than train)")
    splits = {}
    for name in names:
        path = ws.dataset(name)
        if not path.exists():
            raise BevbuildError(f"no dataset for split {name!r}; run `bevbuild accumulate`", path)
        splits[name] = path
    return Inputs(
        thresholds=thresholds,
        queries=queries,
        tau=torch.tensor([thresholds["queries"][q]["tau"] for q in queries], dtype=torch.float32),
        query_embeddings=torch.from_numpy(np.stack([tax.query_embedding(q) for q in queries])),
        splits=splits,
        thresholds_hash=file_hash(ws.thresholds),
    )


# ---- scoring --------------------------------------------------------------------------------

# A method maps (model input (1, Cin, H, W), x dense (1, D, H, W), n) to n draws:
# (1, n, D, H, W) unit (or zero) embedding maps, or HeadDraws.
Method = Callable[[torch.Tensor, torch.Tensor, int], "torch.Tensor | HeadDraws"]


def baseline_methods() -> dict[str, Method]:
    from . import baselines

    return {
        "present": lambda _inp, x, n: baselines.present(x)[:, None],
        "nearest": lambda _inp, x, n: baselines.nearest(x[0])[None, None],
    }


@dataclass
class _MethodScore:
    n_values: list[int]
    queries: list[str]
    deterministic: bool
    iou: dict[str, BestOfNIoU] = field(default_factory=dict)
    cosine: dict[str, MeanCosine] = field(default_factory=dict)
    seconds: float = 0.0
    maps: int = 0

    def __post_init__(self):
        scored = [1] if self.deterministic else self.n_values
        for mask in ("all", "unobs"):
            self.iou[mask] = BestOfNIoU(scored, len(self.queries))
            self.cosine[mask] = MeanCosine()

    def summary(self) -> dict:
        out: dict = {"iou": {q: {} for q in self.queries}, "miou": {}, "cosine": {}, "scored": {}}
        for mask, metric in self.iou.items():
            table = metric.compute()
            count = metric.count
            if self.deterministic:  # one draw: best-of-n is the same for every n
                table = table.expand(-1, len(self.n_values))
                count = count.expand(-1, len(self.n_values))
            for k, q in enumerate(self.queries):
                out["iou"][q][mask] = _percent(table[k])
                out["scored"].setdefault(q, {})[mask] = count[k].tolist()
            out["miou"][mask] = _percent(mean_iou(table))
            out["cosine"][mask] = _number(self.cosine[mask].compute())
        if self.maps:
            out["seconds_per_sample"] = self.seconds / self.maps
        return out


def _percent(values: torch.Tensor) -> list[float | None]:
    return [None if math.isnan(v) else round(100.0 * v, 4) for v in values.tolist()]


def _number(v: float) -> float | None:
    return None if math.isnan(v) else round(v, 6)


def score_split(
    pairs,
    methods: dict[str, tuple[Method, bool]],
    inputs: Inputs,
    samples: int,
    *,
    table: torch.Tensor | None,
    model_input: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    device: str | torch.device = "cpu",
    keep: int = 0,
    indices: list[int] | None = None,
    progress_bar=None,
    description: str = "",
) -> tuple[dict, list[dict]]:
    """Score `methods` ({name: (method, deterministic)}) on every sample of `pairs`.

    `indices`: the samples to score (default all). Returns ({name: summary}, examples):
    `examples` holds, for the first `keep` samples scored,
    x, x* and the first draw of each method as dense (D, H, W) tensors for figures.
    """
    n_values = best_of_n_values(samples)
    queries = inputs.queries
    tau = inputs.tau.to(device)
    q_emb = inputs.query_embeddings.to(device)
    mode = getattr(pairs, "mode", "dense")
    tab = table.to(device) if table is not None else None
    scores = {
        name: _MethodScore(n_values, queries, deterministic)
        for name, (_, deterministic) in methods.items()
    }
    examples: list[dict] = []
    indices = list(range(len(pairs))) if indices is None else list(indices)
    task = progress_bar.add_task(description, total=len(indices)) if progress_bar else None
    for order, i in enumerate(indices):
        present, future = (t[None].to(device) for t in pairs[i])
        x = _dense(present, tab, mode)
        xs = _dense(future, tab, mode)
        seen_future = (xs != 0).any(dim=1)  # (1, H, W)
        masks = {"all": seen_future, "unobs": seen_future & ~(x != 0).any(dim=1)}
        target = torch.einsum("bdhw,qd->bqhw", xs, q_emb) > tau[None, :, None, None]
        inp = model_input(present, x) if model_input is not None else x
        example = {"present": x[0].cpu(), "future": xs[0].cpu()} if order < keep else None
        per_map = max(1, int(xs[0].numel()) * 4)
        for name, (method, deterministic) in methods.items():
            score = scores[name]
            total = 1 if deterministic else samples
            chunk = max(1, min(total, MAP_BUDGET_BYTES // per_map))
            inters, unions = [], []
            drawn = 0
            while drawn < total:
                k = min(chunk, total - drawn)
                t0 = time.perf_counter()
                draws = method(inp, x, k)  # (1, k, D, H, W)
                if not deterministic:
                    if torch.device(device).type == "cuda":
                        torch.cuda.synchronize()
                    score.seconds += time.perf_counter() - t0
                    score.maps += k
                sim, cos = _scores(draws, q_emb, xs)  # (1, k, Q, H, W), (1, k, H, W)
                sims = sim > tau[None, None, :, None, None]
                for mask, m in masks.items():
                    inter, union = intersection_union(sims, target, m)
                    inters.append((mask, inter))
                    unions.append((mask, union))
                    score.cosine[mask].update(cos, m)
                if example is not None and drawn == 0:
                    example[name] = _first_draw(draws)
                drawn += k
                del draws, sim, sims, cos
            for mask in masks:
                inter = torch.cat([t for m, t in inters if m == mask], dim=1)
                union = torch.cat([t for m, t in unions if m == mask], dim=1)
                score.iou[mask].update_counts(inter, union)
        if example is not None:
            examples.append(example)
        if progress_bar is not None:
            progress_bar.advance(task)
    return {name: s.summary() for name, s in scores.items()}, examples


# ---- the stage ------------------------------------------------------------------------------


def benchmark(
    ws,
    recipe,
    *,
    samples: int | None = None,
    model: str | None = None,
    progress: bool = True,
    device: str = "auto",
) -> dict:
    """Score the workspace model and the baselines on every evaluation split; write
    ws.report(model) and return results.json."""
    from .thresholds import _progress

    cfg = recipe.benchmark
    samples = int(samples or cfg.samples)
    if samples < 1:
        raise BevbuildError("--samples must be at least 1")
    name = model or recipe.model.name
    inputs = _inputs(ws, recipe, list(cfg.queries))
    model_dir = ws.model(name)
    if not (model_dir / "checkpoint.pt").is_file():
        raise BevbuildError(f"no trained model {name!r}; run `bevbuild train`", model_dir)
    from .model import load_predictor

    predictor = load_predictor(model_dir, device=device)
    dev = _predictor_device(predictor)
    methods: dict[str, tuple[Method, bool]] = {
        MODEL_METHOD: (lambda inp, _x, n: HeadDraws(*predictor.sample_features(inp, n)), False)
    }
    methods.update({k: (m, True) for k, m in baseline_methods().items()})

    results: dict = {
        "samples": samples,
        "n_values": best_of_n_values(samples),
        "model": name,
        "queries": inputs.queries,
        "thresholds": {q: inputs.thresholds["queries"][q]["tau"] for q in inputs.queries},
        "downsample": int(predictor.downsample),
        "device": str(dev),
        "hashes": {
            "model": predictor.model_hash,
            "thresholds": inputs.thresholds_hash,
            "datasets": {},
        },
        "splits": {},
    }
    figures: dict[str, list[dict]] = {}
    table = None
    bar = _progress(progress)
    with bar:
        for split, path in inputs.splits.items():
            pairs = _open_pairs(path, int(predictor.downsample))
            _check_compatible(pairs, predictor, path)
            table = _table(pairs)
            indices = evenly_spaced(len(pairs), cfg.max_samples)
            torch.manual_seed(recipe.seed)
            summary, examples = score_split(
                pairs,
                methods,
                inputs,
                samples,
                table=table,
                model_input=_model_input(predictor, pairs),
                device=dev,
                keep=cfg.figures,
                indices=indices,
                progress_bar=bar,
                description=f"benchmark {split}",
            )
            summary[MODEL_METHOD]["seconds_per_sample"] = sampling_latency(
                predictor, pairs, indices[:LATENCY_MAPS], samples, dev
            )
            attrs = dict(getattr(pairs, "attrs", {}))
            results["splits"][split] = {
                "samples": len(indices),
                "dataset_samples": len(pairs),
                "methods": summary,
            }
            results["hashes"]["datasets"][split] = {
                "recipe_hash": attrs.get("recipe_hash"),
                "samples": len(pairs),
            }
            figures[split] = examples
    unconditional = None
    if cfg.figures:
        torch.manual_seed(recipe.seed)
        unconditional = predictor.unconditional(8, 0.8).cpu()
    write_report(ws.report(name), recipe, results, inputs, figures, table, unconditional)
    return results


def sampling_latency(predictor, pairs, indices: list[int], n: int, device) -> float | None:
    """Seconds per map of `predictor.sample` (whole D-channel maps, as a user draws them),
    n draws of each of the given samples in one batched call; None without samples."""
    model_input = _model_input(predictor, pairs)  # what score_split feeds the model
    table = _table(pairs)
    table = table.to(device) if table is not None else None
    seconds, maps = 0.0, 0
    for i in indices:
        present = pairs[i][0][None].to(device)
        inp = model_input(present, _dense(present, table, getattr(pairs, "mode", "dense")))
        t0 = time.perf_counter()
        predictor.sample(inp, n)
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize()
        seconds += time.perf_counter() - t0
        maps += n
    return round(seconds / maps, 6) if maps else None


def evenly_spaced(n: int, limit: int | None) -> list[int]:
    """All of range(n), or `limit` indices spread evenly over it (first and last included)."""
    if limit is None or limit >= n:
        return list(range(n))
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, limit)})


def _table(pairs) -> torch.Tensor | None:
    table = getattr(pairs, "embedding_table", None)
    return None if table is None else torch.as_tensor(table, dtype=torch.float32)


def write_report(directory, recipe, results, inputs, figures, table, unconditional=None):
    """results.json, table.md, the figures and the resolved recipe, written atomically."""
    from .atomic import atomic_dir, write_json

    with atomic_dir(directory) as tmp:
        write_json(tmp / "results.json", results)
        (tmp / "table.md").write_text(markdown_table(results))
        recipe.write_resolved(tmp)
        basis = pca_basis(table, figures)
        for split, res in results["splits"].items():
            write_curves(tmp / f"curves-{split}.png", split, res, results)
            if figures.get(split):
                write_qualitative(
                    tmp / f"samples-{split}.png", split, figures[split], basis, inputs
                )
        if unconditional is not None:
            write_unconditional(tmp / "unconditional.png", unconditional, basis)


def _predictor_device(predictor) -> torch.device:
    dev = getattr(predictor, "device", None)
    if dev is not None:
        return torch.device(dev)
    params = getattr(getattr(predictor, "model", None), "parameters", None)
    if params is not None:
        return next(params()).device
    return torch.device("cpu")


def _model_input(predictor, pairs):
    """How the model reads x: the stored counts as they are, or dense embeddings."""
    mode = getattr(pairs, "mode", "dense")
    if predictor.input_mode == "counts":
        if mode != "counts":
            raise BevbuildError(
                "the model reads class counts but this dataset stores dense embeddings"
            )
        return lambda present, _x: present
    return lambda _present, x: x


def _check_compatible(pairs, predictor, path: Path) -> None:
    if int(pairs.dim) != int(predictor.dim):
        raise BevbuildError(
            f"dataset embeddings are {pairs.dim}-d, the model's {predictor.dim}-d; train a model"
            " on this recipe's datasets (`bevbuild train`)",
            path,
        )
    if int(pairs.grid_size) != int(predictor.grid_size):
        raise BevbuildError(
            f"dataset grid is {pairs.grid_size} after downsampling, the model's"
            f" {predictor.grid_size}; train a model on this recipe's datasets (`bevbuild train`)",
            path,
        )


# ---- report ---------------------------------------------------------------------------------


def _fmt(v) -> str:
    return "—" if v is None else f"{v:.2f}"


def table_rows(split_result: dict, queries: list[str], n_values: list[int]):
    """Rows of the paper's Table 1 layout: (label, mask, [model per n], present, nearest)."""
    methods = split_result["methods"]
    model = methods.get(MODEL_METHOD)
    rows = []
    for q in [*queries, "mIoU"]:
        for mask, label in (("all", "All"), ("unobs", "Unobs.")):

            def get(m, q=q, mask=mask):
                if m is None:
                    return [None] * len(n_values)
                return m["miou"][mask] if q == "mIoU" else m["iou"][q][mask]

            row = get(model)
            base = [get(methods.get(b))[0] for b in BASELINES]
            rows.append((q, label, row, base))
    return rows


def markdown_table(results: dict) -> str:
    n_values = results["n_values"]
    queries = results["queries"]
    lines = [f"# Benchmark of `{results['model']}`: best of N = {results['samples']} samples", ""]
    lines.append("IoU in percent over the cells observed in x* (All) and observed in x* but")
    lines.append("not in x (Unobs.); definitions in docs/metrics.md.")
    for split, res in results["splits"].items():
        methods = res["methods"]
        lines += ["", f"## {split} ({_count(res)})", ""]
        head = ["query", "mask", *[f"n = {n}" for n in n_values], *BASELINES]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "|".join(["---"] * 2 + ["---:"] * (len(head) - 2)) + "|")
        for q, mask, row, base in table_rows(res, queries, n_values):
            name = "" if mask != "All" else f"**{q}**" if q == "mIoU" else q
            cells = [name, mask, *map(_fmt, row), *map(_fmt, base)]
            lines.append("| " + " | ".join(cells) + " |")
        cos = [methods.get(m, {}).get("cosine", {}) for m in (MODEL_METHOD, *BASELINES)]
        lines.append("")
        lines.append(
            "Mean cosine similarity (All / Unobs.): "
            + "; ".join(
                f"{m} {_fmt3(c.get('all'))} / {_fmt3(c.get('unobs'))}"
                for m, c in zip((MODEL_METHOD, *BASELINES), cos, strict=True)
            )
            + "."
        )
        t = methods.get(MODEL_METHOD, {}).get("seconds_per_sample")
        if t is not None:
            lines.append(f"Sampling time: {t:.4f} s per map ({results.get('device', '?')}).")
    return "\n".join(lines) + "\n"


def _count(res: dict) -> str:
    n, total = res["samples"], res.get("dataset_samples", res["samples"])
    return f"{n} samples" if n == total else f"{n} of {total} samples, evenly spaced"


def _fmt3(v) -> str:
    return "—" if v is None else f"{v:.3f}"


def rich_tables(results: dict) -> list:
    """The table of each split, for the terminal."""
    from rich.table import Table

    n_values = results["n_values"]
    out = []
    for split, res in results["splits"].items():
        t = Table(title=f"{split}: IoU (%) best of n, model {results['model']!r} ({_count(res)})")
        t.add_column("query")
        t.add_column("mask")
        for n in n_values:
            t.add_column(str(n), justify="right")
        for b in BASELINES:
            t.add_column(b, justify="right", style="dim")
        for q, mask, row, base in table_rows(res, results["queries"], n_values):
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

    from .taxonomy import Taxonomy, normalise_term

    tax = Taxonomy.load("carla")
    by_name = {normalise_term(c.name): c.color for c in tax.classes}
    fallback = matplotlib.colormaps["tab10"]
    out = []
    for k, q in enumerate(queries):
        color = by_name.get(normalise_term(q))
        out.append(np.array(color) / 255 if color is not None else np.array(fallback(k)[:3]))
    return np.stack(out)


def paint_order(inputs: Inputs) -> list[int]:
    """Query indices from the broadest to the most specific: by how many training cells
    were members (thresholds.json `observed_cells`); between equals the earlier query last."""
    observed = inputs.thresholds.get("observed_cells", {})
    counts = [observed.get(q, {}).get("members", 0) for q in inputs.queries]
    return sorted(range(len(counts)), key=lambda k: (-counts[k], -k))


def inference_map(dense: torch.Tensor, inputs: Inputs) -> np.ndarray:
    """(H, W) index of the query each cell is shown as (-1: none), by sufficient similarity.

    A cell can be a member of several queries; the most specific one is shown (the queries
    are painted in `paint_order`, the last one painted wins).
    """
    q_emb = inputs.query_embeddings
    member = torch.einsum("dhw,qd->qhw", dense.float(), q_emb) > inputs.tau[:, None, None]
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
                (MODEL_METHOD, "tab:blue"),
                ("present", "tab:gray"),
                ("nearest", "tab:orange"),
            ):
                if m not in methods:
                    continue
                vals = methods[m]["miou" if q == "mIoU" else "iou"]
                vals = vals[mask] if q == "mIoU" else vals[q][mask]
                y = [np.nan if v is None else v for v in vals]
                label = f"{m} {'All' if mask == 'all' else 'Unobs.'}"
                marker = "o" if m == MODEL_METHOD else None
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
    path: Path, split: str, examples: list[dict], basis: PcaBasis, inputs
) -> None:
    """The paper's Figure 5: x, a sample x̂*, its sufficient-similarity inference, x*, and the
    inference of x* for comparison; embeddings shown by PCA projection."""
    plt = _plt()
    colors = query_colors(inputs.queries)
    has_model = MODEL_METHOD in examples[0]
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
            sample = ex[MODEL_METHOD]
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

    handles = [Patch(color=colors[k], label=q) for k, q in enumerate(inputs.queries)]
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
