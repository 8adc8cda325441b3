"""`bevbuild train` under torchrun (DDP, gloo on the CPU): two processes compute what one
process computes with the same global batch, resume, stop on a time budget together, and
only rank 0 writes or prints.

The two-process runs are real `torchrun --standalone --nproc_per_node 2` subprocesses of the
CLI (and of a small script calling `fit`), one torch thread each."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from fixtures.model import model_pairs, model_recipe

from bevbuild.cli import main
from bevbuild.errors import BevbuildError
from bevbuild.model.config import TINY
from bevbuild.model.data import StepBatches
from bevbuild.model.trainer import TrainOptions, fit, step_seed
from bevbuild.model.vdvae import HVAE, BatchNoise

pytestmark = pytest.mark.usefixtures("model_one_thread")

LOSS_KEYS = ("loss", "elbo", "cos_distance", "kl_prior", "kl_pm", "grad_norm")
MODEL_FILES = {"checkpoint.pt", "model.json", "recipe.toml", "log.jsonl", "curves.png"}
TESTS = Path(__file__).parents[1]  # on sys.path: the `fixtures` package


def _log(model_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (model_dir / "log.jsonl").read_text().splitlines()]


def _torchrun(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    """`torchrun --standalone --nproc_per_node 2 ARGS` with the venv's torchrun."""
    torchrun = Path(sys.executable).with_name("torchrun")
    launcher = [str(torchrun)]
    if not torchrun.exists():  # the same program
        launcher = [sys.executable, "-m", "torch.distributed.run"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(key, None)
    cmd = [*launcher, "--standalone", "--nproc_per_node", "2", *args]
    # A timeout: processes that disagree on when to stop would wait on each other for good.
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def _assert_same_training(one: Path, two: Path, steps: int) -> None:
    """The same per-step losses and final weights, to float rounding (the two-process run
    averages two half-batch means and two half-batch gradients)."""
    a, b = _log(one), _log(two)
    assert [r["step"] for r in a] == [r["step"] for r in b] == list(range(1, steps + 1))
    for ra, rb in zip(a, b, strict=True):
        for key in LOSS_KEYS:
            assert rb[key] == pytest.approx(ra[key], rel=1e-5, abs=1e-6), (ra["step"], key)
        assert rb["skipped"] == ra["skipped"] is False
    ca = torch.load(one / "checkpoint.pt", weights_only=True)
    cb = torch.load(two / "checkpoint.pt", weights_only=True)
    assert ca["step"] == cb["step"] == steps
    for part in ("model", "ema"):
        for key, value in ca[part].items():
            torch.testing.assert_close(cb[part][key], value, rtol=1e-4, atol=1e-5, msg=key)
    assert (ca.get("processes"), cb["processes"]) == (1, 2)


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def test_two_processes_train_as_one_and_resume(tmp_path, model_workspace, capsys):
    """One process, batch 4, 5 steps == torchrun with 2 processes of 2 maps each: 3 steps,
    then --resume to 5. Rank 0 alone writes the model directory and prints the summary."""
    recipe = tmp_path / "recipe.toml"
    import tomli_w

    recipe.write_text(tomli_w.dumps(model_recipe(train={"batch_size": 4}).dump()))
    single, multi = tmp_path / "single", tmp_path / "multi"
    shutil.copytree(model_workspace.root, single)
    shutil.copytree(model_workspace.root, multi)
    before = _files(multi)

    assert main(["-w", str(single), "-p", str(recipe), "train", "--steps", "5", "-q"]) == 0
    capsys.readouterr()
    cli = ["-m", "bevbuild.cli", "-w", str(multi), "-p", str(recipe), "train", "-q"]
    first = _torchrun(*cli, "--steps", "3")
    assert [r["step"] for r in _log(multi / "models" / "hvae")] == [1, 2, 3]
    second = _torchrun(*cli, "--steps", "5", "--resume")

    _assert_same_training(single / "models" / "hvae", multi / "models" / "hvae", 5)
    model_dir = multi / "models" / "hvae"
    assert {p.name for p in model_dir.iterdir()} == MODEL_FILES  # no per-rank or temp files
    assert _files(multi) - before == {"models", "models/hvae"} | {
        f"models/hvae/{name}" for name in MODEL_FILES
    }
    for run in (first, second):
        assert run.stdout.count("model hash") == 1, run.stdout  # one summary: rank 0's
    meta = json.loads((model_dir / "model.json").read_text())
    assert meta["processes"] == 2 and meta["step"] == 5


_SCRIPT = """
import sys
from pathlib import Path

import torch.distributed as dist

sys.path.insert(0, {tests!r})
from fixtures.model import model_pairs
from bevbuild.model.config import TINY
from bevbuild.model.trainer import TrainOptions, fit

out, free_bits = Path(sys.argv[1]), float(sys.argv[2])
dist.init_process_group("gloo")  # fit uses the caller's process group
ds = model_pairs(6, 16, seed=1)
cfg = TINY.replace(free_bits=free_bits)
fit(out / "free-bits", cfg, ds, TrainOptions(steps=3, seed=3, progress=False))
fit(out / "timed", TINY, ds, TrainOptions(minutes=0.01, seed=3, progress=False))
print(f"rank {{dist.get_rank()}} done", flush=True)
dist.destroy_process_group()
"""


def _free_bits_splitting_the_ranks(ds) -> float:
    """A free-bits level that the first batch's mean KL of some block is above, and rank 0's
    half of that batch below: rank-local free bits would then differ from the whole batch's."""
    torch.manual_seed(3)
    model = HVAE(TINY, ds.embedding_table)
    idx = StepBatches(len(ds), 4, 3).batch(0)
    present = torch.stack([ds[i][0] for i in idx])
    future = torch.stack([ds[i][1] for i in idx])
    gen = torch.Generator().manual_seed(step_seed(3, 0))
    with torch.no_grad():
        kl = model(present, future, BatchNoise(gen, 4)).kl_prior_blocks
    whole, half = kl.mean(0), kl[:2].mean(0)
    k = int((whole - half).abs().argmax())
    assert (whole[k] - half[k]).abs() > 1e-3 * whole[k].abs()
    return float(whole[k] + (half[k] - whole[k]) / 2)


def test_free_bits_act_on_the_whole_batch_and_time_budgets_stop_together(tmp_path):
    """fit() under torchrun with free bits that the two halves of the first batch fall on
    either side of equals one process on the whole batch; a `minutes` budget ends both
    processes at the same step (else they would wait on each other until the timeout)."""
    ds = model_pairs(6, 16, seed=1)
    free_bits = _free_bits_splitting_the_ranks(ds)
    script = tmp_path / "ddp_fit.py"
    script.write_text(_SCRIPT.format(tests=str(TESTS)))
    run = _torchrun(str(script), str(tmp_path / "multi"), str(free_bits))
    # the two ranks print at once: their lines may interleave ("rank 1 donerank 0 done")
    ranks = sorted(re.findall(r"rank (\d+) done", run.stdout))
    assert ranks == ["0", "1"], (run.stdout, run.stderr[-2000:])

    cfg = TINY.replace(free_bits=free_bits)
    fit(tmp_path / "single", cfg, ds, TrainOptions(steps=3, seed=3, progress=False))
    _assert_same_training(tmp_path / "single", tmp_path / "multi" / "free-bits", 3)

    timed = tmp_path / "multi" / "timed"
    records = _log(timed)
    assert records and [r["step"] for r in records] == list(range(1, len(records) + 1))
    ckpt = torch.load(timed / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == len(records) == json.loads((timed / "model.json").read_text())["step"]


def test_batch_noise_and_free_bits_split_a_batch_exactly():
    """Two halves of a batch, each with its rows of the batch noise and the batch mean of the
    block KLs, average to the whole batch's loss and gradients (free bits clamping some
    blocks only on the whole batch)."""
    ds = model_pairs(4, 16, seed=5)
    present = torch.stack([ds[i][0] for i in range(4)])
    future = torch.stack([ds[i][1] for i in range(4)])
    torch.manual_seed(0)
    model = HVAE(TINY, ds.embedding_table)

    def noise(start):
        return BatchNoise(torch.Generator().manual_seed(11), 4, start)

    with torch.no_grad():
        kl = model(present, future, noise(0)).kl_prior_blocks
    whole, half = kl.mean(0), kl[:2].mean(0)
    k = int((whole - half).abs().argmax())
    cfg = TINY.replace(free_bits=float(whole[k] + (half[k] - whole[k]) / 2))
    model.cfg = cfg

    def loss_and_grads(terms):
        model.zero_grad()
        terms.loss.backward()
        return terms.loss.detach(), [p.grad.clone() for p in model.parameters()]

    full_loss, full_grads = loss_and_grads(model.loss(present, future, 1.0, noise(0)))
    halves = [
        loss_and_grads(
            model.loss(present[s : s + 2], future[s : s + 2], 1.0, noise(s), lambda _: whole)
        )
        for s in (0, 2)
    ]
    torch.testing.assert_close((halves[0][0] + halves[1][0]) / 2, full_loss)
    for g0, g1, g in zip(halves[0][1], halves[1][1], full_grads, strict=True):
        torch.testing.assert_close((g0 + g1) / 2, g, rtol=1e-4, atol=1e-6)
    # Rank-local free bits (no batch mean) give rank 0's half another gradient.
    local = loss_and_grads(model.loss(present[:2], future[:2], 1.0, noise(0)))
    assert any(not torch.allclose(a, b) for a, b in zip(local[1], halves[0][1], strict=True))


def test_step_batches_shards_split_each_global_batch():
    whole = StepBatches(10, 4, seed=2)
    shards = [StepBatches(10, 4, seed=2, shard=r, shards=2) for r in range(2)]
    for step in range(6):
        assert shards[0].batch(step) + shards[1].batch(step) == whole.batch(step)
    with pytest.raises(ValueError, match="multiple"):
        StepBatches(10, 3, seed=0, shards=2)


def test_batch_not_divisible_by_processes_is_one_line_error(
    tmp_path, model_workspace, monkeypatch, capsys
):
    """Checked before any process group is formed, so every rank exits with it at once."""
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "0")
    with pytest.raises(BevbuildError, match="multiple of the 2 processes"):
        fit(tmp_path / "m", TINY.replace(batch_size=3), model_pairs(4, 16), TrainOptions(steps=1))
    import tomli_w

    recipe = tmp_path / "recipe.toml"
    recipe.write_text(tomli_w.dumps(model_recipe(train={"batch_size": 3}).dump()))
    rc = main(["-w", str(model_workspace.root), "-p", str(recipe), "train", "-q"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "[train] batch_size" in err
    monkeypatch.setenv("WORLD_SIZE", "x")
    with pytest.raises(BevbuildError, match="bad torchrun environment"):
        fit(tmp_path / "m", TINY, model_pairs(4, 16), TrainOptions(steps=1))
