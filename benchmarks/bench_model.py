"""Speed of the reference HVAE: the counts trick, train steps, batched sampling.

    .venv/bin/python benchmarks/bench_model.py               # CPU sections (a few minutes)
    .venv/bin/python benchmarks/bench_model.py --threads 1   # one torch thread
    .venv/bin/python benchmarks/bench_model.py --quick       # without the `paper` model
    .venv/bin/python benchmarks/bench_model.py --efficiency --threads 1  # section 5 only

Inputs are random maps of the right shape (C = 29 classes, the configs' D and grid), so the
numbers are speed only. Sections:

1. Counts trick: the encoders' first 3x3 convolution on the C-channel scaled counts with its
   kernel composed with E (C x D), against the dense D-channel convolution: the same result
   (max |difference| printed), D/C times fewer multiply-adds. Likewise the loss head:
   cos(x̂, x*) from the decoder features without forming the D-channel x̂.
2. Train step time and samples/s of `small` (its batch) and `paper` (batch 1 on a CPU).
3. 32 conditional samples of one map in one batched forward against 32 sequential forwards.
4. With CUDA: the `paper` step time (batch 2, bf16 autocast) and the per-sample latency of
   batched conditional sampling, against the paper's 0.175 s per sample on an RTX 4090.
5. Efficiency of a `small` training step on the CPU: this machine's peak measured in the same
   run with the same threads (a 2048² fp32 matmul; a 3x3 convolution of the model's own
   size, forward and backward), the FLOPs of one step (FlopCounterMode, forward + backward,
   batch as trained, 64x64 maps), and the trainer's own step (`_build`, `_Step`, AdamW, EMA)
   timed: achieved GFLOP/s and their share of each peak. Then the levers, each timed in the
   same rounds as the shipped step (interleaved, median of the per-round ratios): NCHW with
   foreach AdamW (the code before channels_last and fused AdamW), batch 4 (per-sample
   throughput; the batch is a model-quality choice), torch.compile (`--compile`: minutes).
   Wall and process CPU time are both given: under load CPU time is the steadier.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
import types

import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from bevbuild.model.config import get_config
from bevbuild.model.ddp import Processes
from bevbuild.model.head import head_cosine_map
from bevbuild.model.loss import cosine_similarity_map
from bevbuild.model.vdvae import HVAE, FirstConv, count_parameters

C = 29  # CARLA classes


def timed(fn, repeat: int = 3, warmup: int = 1, sync=None) -> float:
    """Best wall time of `repeat` calls after `warmup` calls (seconds)."""
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeat):
        if sync:
            sync()
        t = time.perf_counter()
        fn()
        if sync:
            sync()
        best = min(best, time.perf_counter() - t)
    return best


def random_counts(b: int, h: int, table: torch.Tensor, device="cpu") -> torch.Tensor:
    """Scaled counts (B, C, H, W) with 30% of cells unobserved, like BevDataset's counts."""
    g = torch.Generator().manual_seed(0)
    counts = torch.randint(0, 4, (b, C, h, h), generator=g).float()
    counts *= (torch.rand(b, 1, h, h, generator=g) > 0.3).float()
    norm = torch.einsum("bchw,cd->bdhw", counts, table).norm(dim=1, keepdim=True)
    return torch.where(norm > 0, counts / norm.clamp_min(1e-12), 0.0).to(device)


def unit_table(dim: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    return F.normalize(torch.randn(C, dim, generator=g), dim=1)


def counts_trick(name: str, batch: int) -> None:
    cfg = get_config(name)
    h, d, w = cfg.image_size, cfg.dim, cfg.widths[cfg.image_size]
    table = unit_table(d)
    counts = random_counts(batch, h, table)
    dense = torch.einsum("bchw,cd->bdhw", counts, table)
    conv = FirstConv(d, w)
    with torch.no_grad():
        diff = (conv(counts, table) - conv(dense)).abs().max().item()
        t_dense = timed(lambda: conv(dense))
        t_counts = timed(lambda: conv(counts, table))
    print(
        f"  {name:6s} first conv {d}->{w} at {h}x{h}, batch {batch}: dense {t_dense * 1e3:8.1f} ms,"
        f" counts {t_counts * 1e3:7.1f} ms, x{t_dense / t_counts:5.1f} faster"
        f" (D/C = {d / C:.1f}); max |diff| {diff:.1e}"
    )
    head = torch.nn.Conv2d(cfg.widths[h], d, 1)
    feats = torch.randn(batch, cfg.widths[h], h, h, requires_grad=True)

    def explicit():
        pred = F.normalize(head(feats), dim=1, eps=1e-6)
        cosine_similarity_map(pred, counts, table).sum().backward()

    def composed():
        head_cosine_map(feats, head.weight, head.bias, counts, table).sum().backward()

    with torch.no_grad():
        pred = F.normalize(head(feats), dim=1, eps=1e-6)
        diff = (
            (
                (cosine_similarity_map(pred, counts, table))
                - head_cosine_map(feats, head.weight, head.bias, counts, table)
            )
            .abs()
            .max()
            .item()
        )
    t_e, t_c = timed(explicit, repeat=2), timed(composed, repeat=2)
    print(
        f"  {name:6s} loss head (forward + backward): x̂ formed {t_e * 1e3:8.1f} ms, composed"
        f" {t_c * 1e3:7.1f} ms, x{t_e / t_c:5.1f} faster; max |diff| {diff:.1e}"
    )


def train_step(
    name: str, batch: int, steps: int, device="cpu", autocast=False, warmup: int = 1
) -> float:
    cfg = get_config(name)
    table = unit_table(cfg.dim)
    torch.manual_seed(0)
    model = HVAE(cfg, table).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=cfg.adam_betas)
    x = random_counts(batch, cfg.image_size, table, device)
    sync = torch.cuda.synchronize if device == "cuda" else None

    def step():
        with torch.autocast("cuda", torch.bfloat16, enabled=autocast):
            loss = model.loss(x, x).loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()

    t = timed(step, repeat=steps, warmup=warmup, sync=sync)
    print(
        f"  {name:6s} ({count_parameters(model) / 1e6:5.1f} M parameters) batch {batch}:"
        f" {t:7.3f} s per step, {batch / t:7.2f} samples/s"
    )
    return t


def sampling(
    name: str, n: int, device="cpu", autocast=False, sequential=True, repeat: int = 2
) -> float:
    cfg = get_config(name)
    table = unit_table(cfg.dim)
    torch.manual_seed(0)
    model = HVAE(cfg, table).to(device).eval()
    x = random_counts(1, cfg.image_size, table, device)
    sync = torch.cuda.synchronize if device == "cuda" else None

    def batched():
        with torch.inference_mode(), torch.autocast("cuda", torch.bfloat16, enabled=autocast):
            model.sample(x, n)

    def one_by_one():
        with torch.inference_mode(), torch.autocast("cuda", torch.bfloat16, enabled=autocast):
            for _ in range(n):
                model.sample(x, 1)

    t_b = timed(batched, repeat=repeat, warmup=1 if repeat > 1 else 0, sync=sync)
    line = f"  {name:6s} {n} conditional samples of one map: one batch {t_b:7.3f} s"
    line += f" ({t_b / n * 1e3:7.1f} ms per sample)"
    if sequential:
        t_s = timed(one_by_one, repeat=1, sync=sync)
        line += f", {n} sequential {t_s:7.3f} s, ratio x{t_s / t_b:.2f}"
    print(line)
    return t_b / n


def flops_of(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def peak_matmul(n: int = 2048) -> float:
    """GFLOP/s of an n x n fp32 matmul (best of 5)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n**3 / timed(lambda: a @ b, repeat=5, warmup=2) / 1e9


def peak_conv(batch: int, channels: int, res: int) -> float:
    """GFLOP/s of a 3x3 convolution, forward and backward, channels_last as trained."""
    layout = torch.channels_last
    x = torch.randn(batch, channels, res, res).contiguous(memory_format=layout)
    x.requires_grad_(True)
    conv = torch.nn.Conv2d(channels, channels, 3, padding=1).to(memory_format=layout)
    grad = torch.randn(batch, channels, res, res).contiguous(memory_format=layout)

    def step():
        conv(x).backward(grad)

    return flops_of(step) / timed(step, repeat=30, warmup=5) / 1e9


class SmallStep:
    """The trainer's step on fixed random maps: `_build` (model, EMA, AdamW), `_Step`'s
    gradients (lr, noise, loss, backward, clip), `opt.step()` and the EMA update, as
    `_train_steps` runs them. `before`: NCHW and foreach AdamW (the code before channels-last
    and fused AdamW)."""

    def __init__(self, batch: int | None = None, before: bool = False, compile: bool = False):
        from bevbuild.model.trainer import EMA, Trainee, _build, _Step

        cfg = get_config("small")
        cfg = cfg.replace(batch_size=batch or cfg.batch_size)
        table = unit_table(cfg.dim)
        dataset = types.SimpleNamespace(mode="counts", embedding_table=table)
        dev = torch.device("cpu")
        torch.manual_seed(0)
        model, ema, opt = _build(cfg, dataset, dev, fresh=False)
        layout = torch.channels_last
        if before:
            layout = torch.contiguous_format
            model.to(memory_format=layout)
            ema.to(memory_format=layout)
            opt = torch.optim.AdamW(
                model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay,
                betas=cfg.adam_betas, foreach=True,
            )  # fmt: skip
        run = types.SimpleNamespace(cfg=cfg, procs=Processes(), dev=dev, seed=0)
        self.step, self.opt = _Step(run, Trainee(model, ema, opt)), opt
        if compile:
            self.step.objective = torch.compile(self.step.objective)
        self.ema = EMA(ema, model, cfg.ema_rate)
        self.batch = cfg.batch_size
        self.present = random_counts(self.batch, cfg.image_size, table).contiguous(
            memory_format=layout
        )
        self.future = random_counts(self.batch, cfg.image_size, table).roll(1, 0)
        self.future = self.future.contiguous(memory_format=layout)
        self.i = 0

    def gradients(self) -> None:
        self.step.gradients(self.i, self.present, self.future, 0)

    def __call__(self) -> None:
        self.gradients()
        self.opt.step()
        self.ema.update()
        self.i += 1


def efficiency(rounds: int, compile: bool) -> None:
    threads = torch.get_num_threads()
    mm = peak_matmul()
    conv = peak_conv(2, 24, 32)  # the decoder's and encoders' 3x3 at 32x32: the most time
    print(f"  peak, {threads} thread(s): matmul 2048² fp32 {mm:6.1f} GFLOP/s; 3x3 conv 24->24"
          f" at 32x32, batch 2, forward + backward {conv:6.1f} GFLOP/s")  # fmt: skip
    variants = {"shipped": SmallStep(), "NCHW, foreach AdamW": SmallStep(before=True)}
    variants["batch 4"] = SmallStep(batch=4)
    if compile:
        t = time.perf_counter()
        variants["torch.compile"] = step = SmallStep(compile=True)
        step()
        print(f"  torch.compile: first step (compiling) {time.perf_counter() - t:.1f} s")
    flops = flops_of(variants["shipped"].gradients)
    for v in variants.values():  # warm-up
        v(), v()
    wall = {k: [] for k in variants}
    cpu = {k: [] for k in variants}
    for _ in range(rounds):  # interleaved: every variant sees the same load
        for name, v in variants.items():
            t, c = time.perf_counter(), time.process_time()
            v(), v()
            wall[name].append((time.perf_counter() - t) / 2)
            cpu[name].append((time.process_time() - c) / 2)
    s_wall, s_cpu = statistics.median(wall["shipped"]), statistics.median(cpu["shipped"])
    print(f"  small step, batch 2: {flops / 1e9:.2f} GFLOP (forward + backward); median of"
          f" {rounds}x2 steps {s_wall:.3f} s wall, {s_cpu:.3f} s CPU")  # fmt: skip
    for clock, s in (("wall", s_wall), ("CPU", s_cpu)):
        achieved = flops / s / 1e9
        print(f"  achieved ({clock}) {achieved:6.1f} GFLOP/s: {achieved / mm:6.1%} of the matmul"
              f" peak, {achieved / conv:6.1%} of the conv peak")  # fmt: skip
    for name, v in variants.items():
        if name == "shipped":
            continue
        # Time a map (batch 4) or a step (the rest), the variant's over the shipped one's,
        # per round: above 1 the shipped step is faster.
        per = 2 / v.batch
        r_wall = statistics.median(
            b * per / a for a, b in zip(wall["shipped"], wall[name], strict=True)
        )
        r_cpu = statistics.median(
            b * per / a for a, b in zip(cpu["shipped"], cpu[name], strict=True)
        )
        unit = "map" if v.batch != 2 else "step"
        print(f"  {name:20s} {statistics.median(wall[name]):.3f} s wall a step; its time a {unit}"
              f" over the shipped one's: x{r_wall:.2f} (wall), x{r_cpu:.2f} (CPU)")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="skip the paper model on the CPU")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--efficiency", action="store_true", help="section 5 only")
    parser.add_argument("--rounds", type=int, default=8, help="section 5's interleaved rounds")
    parser.add_argument("--compile", action="store_true", help="section 5: torch.compile too")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as bevbuild train does
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(
        f"CPU: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__},"
        f" {torch.get_num_threads()} threads; load average {load}"
    )
    if args.efficiency:
        print("5. efficiency of a small training step (this machine's peak, the same threads)")
        efficiency(args.rounds, args.compile)
        return
    print("1. counts trick (first conv on C channels with W·Eᵀ; loss head without x̂)")
    counts_trick("small", 8)
    if not args.quick:
        counts_trick("paper", 1)
    print("2. train step (random counts maps, AdamW, clip); paper: one step, no warm-up")
    train_step("small", get_config("small").batch_size, steps=5)
    if not args.quick:
        train_step("paper", 1, steps=1, warmup=0)
    print("3. batched against sequential conditional sampling")
    sampling("small", 32)
    sampling("tiny", 32)
    if not args.quick:
        sampling("paper", 2, sequential=False, repeat=1)
    if torch.cuda.is_available():
        print(f"4. GPU: {torch.cuda.get_device_name()} (bf16 autocast)")
        train_step("paper", 2, steps=5, device="cuda", autocast=True)
        per = sampling("paper", 32, device="cuda", autocast=True)
        print(f"  paper per-sample latency {per:.3f} s against 0.175 s on an RTX 4090 (paper)")
    else:
        print("4. GPU: no CUDA device here; the paper-scale GPU timings were not measured")
    print("5. efficiency of a small training step (this machine's peak, the same threads)")
    efficiency(args.rounds, args.compile)
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"load average at the end {load}")


if __name__ == "__main__":
    main()
