"""Scoring the draws of methods on one evaluation split, protocol `bevbuild-benchmark/3`
(docs/metrics.md; the math is `bevbuild.metrics`), and the sampling time of the predictor
under test.

Per sample: x, x* at the dataset's resolution; the masks All (observed in x*) and Unobs.
(observed in x*, not in x); the ground-truth membership b(x*) per query. Each method is given
x at its own resolution (pooled by its `downsample` f) and its draws are scored at the
dataset's: for nearest upsampling, cos(upsampled x̂, e_q) is the upsampled cosine map, so the
coarse similarity maps are thresholded and then upsampled, which is exact; the cosine to x*
over a mask M is Σ_c x̂_c · (Σ of x* over the cells of c in M). A draw is reduced to its
(Q, H, W) membership maps and two sums at once, so memory stays at a few maps.

The sampling time is a measurement of the machine, not a metric: results.json and table.md
report it, behaviour comparisons leave it out.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from ..errors import BevbuildError
from ..metrics import (
    MASKS,
    BestOfNIoU,
    MeanCosine,
    SampleSet,
    best_of_n_values,
    intersection_union,
    mean_iou,
    present_queries,
    range_bands,
    truth_counts,
)
from .inputs import Queries

MAP_BUDGET_BYTES = 256 * 2**20  # drawn maps held at once (float32)
LATENCY_MAPS = 2  # samples whose sampling is timed per split


@dataclass
class HeadDraws:
    """n draws held as features and a 1x1 head: x̂ = normalise(W h + b) (a predictor's
    optional `sample_head`).

    Everything scored of a draw is linear in x̂ up to its norm, so it is computed in the head's
    K channels (the math is `bevbuild.model.head`): q·x̂ = ((qW)·h + q·b) / |y| and
    |y|² = hᵀ(WᵀW)h + 2(Wᵀb)·h + b·b. The (n, D, H, W) maps are never formed; `maps` forms
    them for figures."""

    features: torch.Tensor  # (1, n, K, H, W)
    weight: torch.Tensor  # (D, K)
    bias: torch.Tensor  # (D,)

    def maps(self, count: int | None = None) -> torch.Tensor:
        """(1, count, D, H, W) unit maps of the first `count` draws (all by default)."""
        from ..model.head import head_maps

        h = self.features[0, :count].float()
        return head_maps(h, self.weight.float(), self.bias.float())[None]

    def scores(
        self, q_emb: torch.Tensor, sums: torch.Tensor, cache: dict | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(1, n, Q, H, W) cosines to the queries and (1, n, M) Σ_cells x̂·sums[m] for
        sums (M, D, H, W). `cache` keeps Wᵀ sums across the chunks of one sample's draws."""
        from ..model.head import head_dots, head_inverse_norm

        h = self.features[0].float()  # (n, K, H, W)
        w, b = self.weight.float(), self.bias.float()
        inv = head_inverse_norm(h, w, b)  # (n, H, W)
        sims = head_dots(h, w, b, q_emb) * inv[:, None]
        key = (self.weight.data_ptr(), tuple(self.weight.shape), sums.data_ptr())
        pulled = None if cache is None else cache.get(key)
        if pulled is None:  # Wᵀ sums (M, K, H, W) and b·sums (M, cells)
            pulled = (
                torch.nn.functional.conv2d(sums, w.t()[:, :, None, None]),
                torch.einsum("d,mdhw->mhw", b, sums).flatten(1),
            )
            if cache is not None:
                cache[key] = pulled
        pulled, bias_dots = pulled
        # Σ_cells (h·Wᵀs + b·s) / |y| as two matrix products over (channels x cells).
        n, m = h.shape[0], pulled.shape[0]
        scaled = (h * inv[:, None]).reshape(n, -1)
        dots = scaled @ pulled.reshape(m, -1).t()
        dots = dots + inv.reshape(n, -1) @ bias_dots.t()
        return sims[None], dots[None]


def plain_scores(draws: torch.Tensor, q_emb: torch.Tensor, sums: torch.Tensor):
    """Draws (1, n, D, H, W), normalised per cell (zero cells stay zero)."""
    d = torch.nn.functional.normalize(draws[0].float(), dim=1)
    n, dim, h, w = d.shape
    flat = d.reshape(n, dim, h * w)
    sims = torch.matmul(q_emb, flat).reshape(n, -1, h, w)
    dots = flat.reshape(n, -1) @ sums.reshape(len(sums), -1).t()  # (n, M)
    return sims[None], dots[None]


def _scores(draws, q_emb, sums, cache=None):
    if isinstance(draws, HeadDraws):
        return draws.scores(q_emb, sums, cache)
    return plain_scores(draws, q_emb, sums)


def sum_pool(maps: torch.Tensor, f: int) -> torch.Tensor:
    """(B, C, H, W) -> (B, C, H/f, W/f) sums over f x f blocks."""
    if f == 1:
        return maps
    b, c, h, w = maps.shape
    return maps.reshape(b, c, h // f, f, w // f, f).sum(dim=(3, 5))


def upsample(maps: torch.Tensor, f: int) -> torch.Tensor:
    """Nearest upsampling of the last two dimensions by f."""
    if f == 1:
        return maps
    return maps.repeat_interleave(f, dim=-2).repeat_interleave(f, dim=-1)


# A method draws `k` maps of sample `index` from x at its resolution, starting at draw
# `start`: (1, k, D, H/f, W/f) maps or HeadDraws.
Draw = Callable[[int, torch.Tensor, int, int], "torch.Tensor | HeadDraws"]


@dataclass
class Method:
    name: str
    draw: Draw
    downsample: int = 1
    deterministic: bool = False
    # A predictor's draws for several maps in one call: x (B, D, h, w), start, k ->
    # (B, k, D, h, w) maps or HeadDraws; None: one map a call (stores).
    draw_batch: Callable | None = None


def chunk_size(total: int, xin: torch.Tensor, maps: int = 1) -> int:
    """Draws a call so that `maps` maps' draws of x's size fit MAP_BUDGET_BYTES (float32)."""
    per_map = max(1, int(xin[0].numel()) * 4) * maps
    return max(1, min(total, MAP_BUDGET_BYTES // per_map))


def _split_draws(draws, b: int):
    """Map b of a batch's draws, as one map's: (1, k, ...) maps or HeadDraws."""
    if isinstance(draws, HeadDraws):
        return HeadDraws(draws.features[b : b + 1], draws.weight, draws.bias)
    return draws[b : b + 1]


def batch_counts(
    method: Method, xins: list[torch.Tensor], total: int, truths: list, queries: Queries, examples
) -> list[DrawCounts]:
    """`total` draws of each of B maps (their x in `xins`) drawn together, B maps a call, in
    chunks that fit MAP_BUDGET_BYTES for the B maps; each map's share of a chunk is reduced
    as `draw_counts` reduces one map's, so memory stays at one chunk."""
    x = torch.cat(xins)
    chunk = chunk_size(total, xins[0], len(xins))
    counts = [DrawCounts(method, truth, queries) for truth in truths]
    for start in range(0, total, chunk):
        k = min(chunk, total - start)
        draws = method.draw_batch(x, start, k)
        _check_draws(method.name, draws, (len(xins), k, *x.shape[1:]))
        for b in range(len(truths)):
            counts[b].add(_split_draws(draws, b), examples[b] if start == 0 else None)
        del draws
    for c in counts:
        c.cache.clear()  # every draw is in
    return counts


def _check_draws(name: str, draws, want: tuple[int, ...]) -> None:
    if isinstance(draws, HeadDraws):
        got = (*draws.features.shape[:2], draws.weight.shape[0], *draws.features.shape[3:])
    elif isinstance(draws, torch.Tensor):
        got = tuple(draws.shape)
    else:
        raise BevbuildError(f"predictor {name!r} returned {type(draws).__name__}, not a tensor")
    if tuple(got) != want:
        raise BevbuildError(
            f"predictor {name!r} returned draws of shape {tuple(got)}, expected {want}"
            " (B, n, D, H, W) for its input (B, D, H, W)"
        )
    values = draws.features if isinstance(draws, HeadDraws) else draws
    if not values.is_floating_point():
        raise BevbuildError(f"predictor {name!r} returned {values.dtype} draws, not floats")
    if not bool(torch.isfinite(values).all()):
        bad = int((~torch.isfinite(values)).sum())
        raise BevbuildError(
            f"predictor {name!r} returned draws with {bad} non-finite values (NaN or ±inf);"
            " nothing was scored"
        )


@dataclass
class _MethodScore:
    n_values: list[int]
    queries: list[str]
    bands: torch.Tensor  # (R, H, W) range bands (metrics.range_bands)
    iou: BestOfNIoU = field(init=False)
    cosine: dict[str, MeanCosine] = field(init=False)
    sample_set: SampleSet = field(init=False)

    def __post_init__(self):
        self.iou = BestOfNIoU(self.n_values, len(self.queries))
        self.cosine = {m: MeanCosine() for m in MASKS}
        self.sample_set = SampleSet(len(self.queries), self.bands)

    def update(self, counts: DrawCounts, truth: SampleTruth) -> None:
        """One sample's counts from `draw_counts`."""
        for j, m in enumerate(MASKS):
            inter, union = torch.cat(counts.inters[m], dim=1), torch.cat(counts.unions[m], dim=1)
            self.iou.update_counts(m, inter, union, truth.truth[m])
            self.cosine[m].update(torch.cat(counts.dots, dim=1)[..., j], truth.cells[m])
        pred = torch.cat(counts.members, dim=1)[0]  # (N, Q, H, W)
        self.sample_set.update(pred, truth.target[0], {m: truth.masks[m][0] for m in MASKS})

    def summary(self) -> dict:
        table = self.iou.compute()
        out: dict = {"iou": {q: {} for q in self.queries}, "miou": {}, "cosine": {}}
        out["scored"] = {q: {} for q in self.queries}
        samples = len(self.iou.counts("all")[0])
        for m in MASKS:
            for k, q in enumerate(self.queries):
                out["iou"][q][m] = percent(table[m][k])
                absent = bool(torch.isnan(table[m][k]).all())
                out["scored"][q][m] = [0 if absent else samples] * len(self.n_values)
            out["miou"][m] = percent(mean_iou(table[m]))
            out["cosine"][m] = number(self.cosine[m].compute())
        out.update(self.sample_set.compute(self.iou, self.queries))
        return out


def percent(values: torch.Tensor) -> list[float | None]:
    return [None if math.isnan(v) else round(100.0 * v, 4) for v in values.tolist()]


def number(v: float) -> float | None:
    return None if math.isnan(v) else round(v, 6)


@dataclass
class SampleTruth:
    """One evaluation sample as every method is scored against it."""

    masks: dict[str, torch.Tensor]  # {mask: (1, H, W) bool}
    target: torch.Tensor  # (1, Q, H, W) bool: b(x*)
    truth: dict[str, torch.Tensor]  # {mask: (1, Q)} ground-truth member cells in the mask
    cells: dict[str, torch.Tensor]  # {mask: (1,)} cells in the mask
    sums: dict[int, torch.Tensor]  # {f: (M, D, H/f, W/f)} x* over each mask, sum-pooled by f


def sample_truth(x, xs, queries: Queries, factors) -> SampleTruth:
    """The masks All and Unobs., b(x*) per query and the sums the cosine needs, of x, x*
    (1, D, H, W)."""
    q_emb, tau = queries.embeddings, queries.tau
    seen = (xs != 0).any(dim=1)  # (1, H, W)
    masks = {"all": seen, "unobs": seen & ~(x != 0).any(dim=1)}
    target = torch.einsum("bdhw,qd->bqhw", xs, q_emb) > tau[None, :, None, None]
    truth = {m: truth_counts(target, masks[m]) for m in MASKS}
    cells = {m: masks[m].sum(dim=(-2, -1)) for m in MASKS}
    masked = torch.cat([xs * masks[m][:, None] for m in MASKS])  # (2, D, H, W)
    sums = {f: sum_pool(masked, f) for f in factors}
    return SampleTruth(masks, target, truth, cells, sums)


@dataclass
class DrawCounts:
    """A method's draws of one sample against its truth, reduced chunk by chunk (`add`):
    {mask: [(1, k, Q)]} intersections and unions, [(1, k, M)] cosine sums and
    [(1, k, Q, H, W)] membership maps at the dataset's resolution (what protocol 3 needs of
    the set of draws)."""

    method: Method
    truth: SampleTruth
    queries: Queries  # on the scoring device
    inters: dict = field(default_factory=lambda: {m: [] for m in MASKS})
    unions: dict = field(default_factory=lambda: {m: [] for m in MASKS})
    dots: list = field(default_factory=list)
    members: list = field(default_factory=list)
    cache: dict = field(default_factory=dict)  # what the chunks of one sample's draws share

    def add(self, draws, example: dict | None = None) -> None:
        """One chunk of the draws reduced; its first draw into `example` (when given)."""
        f, truth = self.method.downsample, self.truth
        sim, dot = _scores(draws, self.queries.embeddings, truth.sums[f], self.cache)
        pred = upsample(sim > self.queries.tau[None, None, :, None, None], f)  # (1, k, Q, H, W)
        for m in MASKS:
            inter, union = intersection_union(pred, truth.target, truth.masks[m])
            self.inters[m].append(inter)
            self.unions[m].append(union)
        self.dots.append(dot)  # (1, k, M)
        self.members.append(pred)
        if example is not None:
            example[self.method.name] = first_map(draws, f)


def draw_counts(
    method: Method, index: int, xin, total: int, truth: SampleTruth, queries: Queries, example=None
) -> DrawCounts:
    """`total` draws of `method` from x (pooled by its downsample), in chunks that fit
    MAP_BUDGET_BYTES, reduced to `DrawCounts`; the first draw goes into `example` (when
    given)."""
    chunk = chunk_size(total, xin)
    counts = DrawCounts(method, truth, queries)
    for start in range(0, total, chunk):
        k = min(chunk, total - start)
        draws = method.draw(index, xin, start, k)
        _check_draws(method.name, draws, (1, k, *xin.shape[1:]))
        counts.add(draws, example if start == 0 else None)
        del draws
    counts.cache.clear()  # every draw is in
    return counts


def score_split(
    split,
    methods: list[Method],
    queries: Queries,
    samples: int,
    indices: list[int],
    *,
    device: str | torch.device = "cpu",
    keep: int = 0,
    progress_bar=None,
    description: str = "",
    batch_size: int = 1,
) -> tuple[dict, list[dict], list[str]]:
    """Score `methods` on the samples `indices` of `split` (a `SplitReader`).

    Returns ({name: summary}, examples, {mask: absent queries}): `examples` holds, for the
    first `keep` samples, x, x* and the first draw of each method as dense (D, H, W) tensors
    at the dataset's resolution, for figures. With `batch_size` B > 1 a method that can
    (`draw_batch`: a predictor) draws B maps in one call; the scoring is the same."""
    n_values = best_of_n_values(samples)
    on_device = Queries(queries.names, queries.tau.to(device), queries.embeddings.to(device))
    bands = range_bands(split.grid_size, float(split.attrs.get("resolution_m", 1.0)))
    scores = {m.name: _MethodScore(n_values, queries.names, bands) for m in methods}
    factors = sorted({m.downsample for m in methods})
    examples: list[dict] = []
    task = progress_bar.add_task(description, total=len(indices)) if progress_bar else None
    step = max(1, int(batch_size))
    for first in range(0, len(indices), step):
        batch = indices[first : first + step]
        read = [split.sample(i, factors, device) for i in batch]
        truths = [sample_truth(x, xs, on_device, factors) for x, xs, _ in read]
        shown = [
            {"present": x[0].cpu(), "future": xs[0].cpu()} if order < keep else None
            for order, (x, xs, _) in enumerate(read, first)
        ]
        # Each method reads its own copy: a predictor that writes into x in place must not
        # change what the next method (or a figure) is given.
        drawn = {
            m.name: batch_counts(m, [r[2][m.downsample].clone() for r in read],
                                 1 if m.deterministic else samples, truths, on_device, shown)
            for m in methods
            if m.draw_batch is not None and len(batch) > 1
        }  # fmt: skip
        for b, (i, (_, _, pooled)) in enumerate(zip(batch, read, strict=True)):
            for method in methods:
                total = 1 if method.deterministic else samples
                if method.name in drawn:
                    counts = drawn[method.name][b]
                else:
                    xin = pooled[method.downsample].clone()
                    counts = draw_counts(method, i, xin, total, truths[b], on_device, shown[b])
                scores[method.name].update(counts, truths[b])
            if shown[b] is not None:
                examples.append(shown[b])
            if progress_bar is not None:
                progress_bar.advance(task)
    # Presence depends on the ground truth only: the same for every method.
    truth_of = scores[methods[0].name].iou.counts if methods else None
    absent = {
        m: [
            q
            for q, present in zip(queries.names, present_queries(truth_of(m)[2]), strict=True)
            if not present
        ]
        if truth_of is not None
        else list(queries.names)
        for m in MASKS
    }
    return {name: s.summary() for name, s in scores.items()}, examples, absent


def first_map(draws, f: int) -> torch.Tensor:
    """The first draw as a (D, H, W) unit map at the dataset's resolution (CPU)."""
    m = draws.maps(1)[0, 0] if isinstance(draws, HeadDraws) else draws[0, 0].float()
    return upsample(torch.nn.functional.normalize(m, dim=0), f).cpu()


def sampling_latency(predictor, xs: list[torch.Tensor], n: int, device) -> dict | None:
    """Seconds per map of `predictor.sample` (whole D-channel maps, as a user draws them):
    one map alone (n = 1) and n draws of a map in one batched call; None without maps."""
    if not xs:
        return None
    cuda = torch.device(device).type == "cuda"

    def timed(x, k):
        t0 = time.perf_counter()
        predictor.sample(x, k)
        if cuda:
            torch.cuda.synchronize()
        return time.perf_counter() - t0

    one = sum(timed(x, 1) for x in xs) / len(xs)
    batched = sum(timed(x, n) for x in xs) / (len(xs) * n)
    return {"one_map": round(one, 6), "batched_per_map": round(batched, 6), "n": n}


def split_latency(predictor, reader, indices, f: int, n: int, device) -> dict | None:
    """`sampling_latency` on x (pooled by f) of the first LATENCY_MAPS scored samples."""
    xs = [reader.sample(i, [f], device)[2][f] for i in indices[:LATENCY_MAPS]]
    return sampling_latency(predictor, xs, n, device)
