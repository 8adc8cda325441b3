"""Training never loses a model: a fresh run that crashes or is interrupted leaves the old
one whole; damaged checkpoints and a resume with nothing to resume are one-line errors;
Ctrl-C says how to go on."""

from __future__ import annotations

import hashlib
import json
import shutil

import pytest
import torch
from fixtures.model import ModelPairs, model_pairs, model_recipe, model_scene_counts, model_table

from bevbuild.cli import main
from bevbuild.errors import BevbuildError
from bevbuild.model import load_predictor
from bevbuild.model.checkpoint import staging_dir
from bevbuild.model.config import TINY
from bevbuild.model.trainer import EMA, TrainOptions, fit

pytestmark = pytest.mark.usefixtures("model_one_thread")


def _quiet(**options) -> TrainOptions:
    """Training options without a progress bar."""
    return TrainOptions(progress=False, **options)


def _digest(model_dir):
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(model_dir.iterdir())
        if p.is_file()
    }


class _TallerFutureAt(ModelPairs):
    """A dataset whose sample `bad` has an x* of another height: the batch that holds it
    cannot be stacked, so training crashes at that step (as on a damaged dataset)."""

    def __init__(self, bad: int, n: int = 4, grid: int = 16):
        p, f = model_scene_counts(n, grid)
        super().__init__(p, f, model_table())
        self.bad = bad

    def __getitem__(self, i):
        present, future = super().__getitem__(i)
        if i == self.bad:
            future = torch.cat([future, future[:, :1]], dim=1)
        return present, future


def test_a_fresh_run_that_crashes_before_its_first_checkpoint_keeps_the_old_model(tmp_path):
    out = fit(tmp_path / "m", TINY, model_pairs(4, 16), _quiet(steps=2, seed=0))
    before = _digest(out)
    crashing = _TallerFutureAt(bad=3)  # batch size 2: the second step reads sample 3 or not
    with pytest.raises(RuntimeError):
        fit(out, TINY, crashing, _quiet(steps=50, seed=0, checkpoint_every=100))
    assert _digest(out) == before  # the old model, byte for byte
    assert load_predictor(out, "cpu").step == 2


class _CtrlCAtRead(ModelPairs):
    """Ctrl-C while the loader reads the `at`-th sample (between two steps)."""

    def __init__(self, at: int, n: int = 4, grid: int = 16):
        p, f = model_scene_counts(n, grid, seed=1)
        super().__init__(p, f, model_table())
        self.at, self.reads = at, 0

    def __getitem__(self, i):
        self.reads += 1
        if self.reads == self.at:
            raise KeyboardInterrupt
        return super().__getitem__(i)


def test_ctrl_c_in_a_fresh_run_leaves_the_old_model_and_the_rerun_resumes(tmp_path):
    ds = model_pairs(4, 16, seed=1)
    out = fit(tmp_path / "m", TINY, ds, _quiet(steps=2, seed=0))
    before = _digest(out)
    interrupted = _CtrlCAtRead(at=2 * TINY.batch_size + 1)  # in the third step's batch
    with pytest.raises(KeyboardInterrupt):
        fit(out, TINY, interrupted, _quiet(steps=6, seed=5, checkpoint_every=100))
    assert _digest(out) == before  # the partial checkpoint did not overwrite the old model
    staged = staging_dir(out)
    assert json.loads((staged / "model.json").read_text())["step"] == 2
    # The rerun goes on from the interrupted run, not from the old model, and equals an
    # uninterrupted run of the same seed.
    fit(out, TINY, ds, _quiet(steps=6, seed=5, checkpoint_every=100, resume=True))
    assert not staged.exists()
    whole = fit(tmp_path / "whole", TINY, ds, _quiet(steps=6, seed=5))
    a = torch.load(out / "checkpoint.pt", weights_only=True)
    b = torch.load(whole / "checkpoint.pt", weights_only=True)
    assert a["step"] == 6 and a["model_hash"] == b["model_hash"]
    assert [json.loads(x)["step"] for x in (out / "log.jsonl").read_text().splitlines()] == [
        1, 2, 3, 4, 5, 6
    ]  # fmt: skip


def test_resume_without_a_checkpoint_says_so_and_starts_from_step_0(tmp_path, capsys):
    out = fit(tmp_path / "m", TINY, model_pairs(4, 16), _quiet(steps=2, resume=True))
    err = capsys.readouterr().err.strip()
    assert err == f"warning: {out}: no checkpoint to resume from; training from step 0"
    assert json.loads((out / "model.json").read_text())["step"] == 2


def _cli_workspace(tmp_path, model_workspace):
    import tomli_w

    ws = tmp_path / "ws"
    shutil.copytree(model_workspace.root, ws)
    recipe = tmp_path / "recipe.toml"
    recipe.write_text(tomli_w.dumps(model_recipe().dump()))
    return ws, ["-w", str(ws), "-p", str(recipe)]


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    return err


def test_cli_resume_without_a_checkpoint_says_so(tmp_path, model_workspace, capsys):
    ws, args = _cli_workspace(tmp_path, model_workspace)
    assert main([*args, "train", "--steps", "2", "--resume", "-q"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"warning: {ws / 'models' / 'hvae'}: no checkpoint to resume from; training"
                   " from step 0"]  # fmt: skip


def _damage(path, edit):
    ckpt = torch.load(path, weights_only=True)
    edit(ckpt)
    torch.save(ckpt, path)


@pytest.mark.parametrize("damage", ["no config", "weights of another model"])
def test_cli_damaged_checkpoint_is_one_line_error(tmp_path, model_workspace, capsys, damage):
    ws, args = _cli_workspace(tmp_path, model_workspace)
    assert main([*args, "train", "--steps", "2", "-q"]) == 0
    capsys.readouterr()
    ckpt = ws / "models" / "hvae" / "checkpoint.pt"
    if damage == "no config":
        _damage(ckpt, lambda c: c.pop("config"))
        expected = "damaged checkpoint: no 'config'"
    else:
        other = fit(tmp_path / "other", TINY.replace(width=8), model_pairs(4, 16), _quiet(steps=1))
        theirs = torch.load(other / "checkpoint.pt", weights_only=True)

        def swap(c):
            c["model"], c["ema"] = theirs["model"], theirs["ema"]

        _damage(ckpt, swap)
        expected = "do not fit the model's config"
    assert main([*args, "train", "--steps", "3", "--resume", "-q"]) == 2
    assert expected in _one_line_error(capsys)
    # Scoring it reads the checkpoint through the predictor: the CLI prints that in one line.
    from bevbuild.cli import one_line

    with pytest.raises(BevbuildError) as err:
        load_predictor(ws / "models" / "hvae")
    message = one_line(str(err.value))
    assert "\n" not in message and expected in message
    if damage != "no config":  # the summary of load_weights, not torch's report cut short
        assert "checkpoint's EMA weights do not fit the model's config: " in message
        assert "missing" in message or "reshaped" in message


def test_ctrl_c_prints_how_to_go_on_and_exits_130(tmp_path, model_workspace, capsys, monkeypatch):
    _, args = _cli_workspace(tmp_path, model_workspace)

    def interrupt(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(EMA, "update", interrupt)
    assert main([*args, "train", "--steps", "3", "-q"]) == 130
    assert capsys.readouterr().err.strip() == "interrupted; rerun to resume"


def _uninterrupted(tmp_path, ds, steps, seed):
    out = fit(tmp_path / "whole", TINY, ds, _quiet(steps=steps, seed=seed))
    return torch.load(out / "checkpoint.pt", weights_only=True)["model_hash"]


def test_a_real_sigint_mid_step_is_honoured_after_the_step_and_resumes_exactly(
    tmp_path, monkeypatch
):
    import os
    import signal

    ds = model_pairs(4, 16, seed=2)
    real_update, calls = EMA.update, {"n": 0}

    def sigint_in_step_3(self):
        calls["n"] += 1
        if calls["n"] == 3:  # half-way through the update of step 3
            os.kill(os.getpid(), signal.SIGINT)
        return real_update(self)

    monkeypatch.setattr(EMA, "update", sigint_in_step_3)
    out = tmp_path / "m"
    before = signal.getsignal(signal.SIGINT)  # whatever earlier code in this process left
    with pytest.raises(KeyboardInterrupt):
        fit(out, TINY, ds, _quiet(steps=6, seed=7, checkpoint_every=100))
    monkeypatch.undo()
    assert signal.getsignal(signal.SIGINT) is before  # restored
    staged = torch.load(staging_dir(out) / "checkpoint.pt", weights_only=True)
    assert staged["step"] == 3  # step 3 completed, then training stopped
    assert not out.exists()  # no finished model: nothing was published
    fit(out, TINY, ds, _quiet(steps=6, seed=7, checkpoint_every=100, resume=True))
    got = torch.load(out / "checkpoint.pt", weights_only=True)["model_hash"]
    assert got == _uninterrupted(tmp_path, ds, 6, 7)


def test_an_interrupt_inside_an_update_keeps_the_last_checkpoint(tmp_path, monkeypatch):
    """A second Ctrl-C (or any interrupt) while the weights are half-updated must not save
    them as a complete step: the last checkpoint stays, and the resume is still exact."""
    ds = model_pairs(4, 16, seed=2)
    real_update, calls = EMA.update, {"n": 0}

    def interrupt_in_step_3(self):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real_update(self)

    monkeypatch.setattr(EMA, "update", interrupt_in_step_3)
    out = tmp_path / "m"
    with pytest.raises(KeyboardInterrupt):
        fit(out, TINY, ds, _quiet(steps=6, seed=7, checkpoint_every=2))
    monkeypatch.undo()
    assert torch.load(staging_dir(out) / "checkpoint.pt", weights_only=True)["step"] == 2
    fit(out, TINY, ds, _quiet(steps=6, seed=7, checkpoint_every=2, resume=True))
    got = torch.load(out / "checkpoint.pt", weights_only=True)["model_hash"]
    assert got == _uninterrupted(tmp_path, ds, 6, 7)


def test_sigint_to_a_training_process_says_so_exits_130_and_keeps_the_model(
    tmp_path, model_workspace
):
    """A real `bevbuild train` process, a real SIGINT: one line, exit 130, the finished
    model untouched, the interrupted run's checkpoint staged for `--resume`."""
    import signal
    import subprocess
    import sys
    import time

    ws, args = _cli_workspace(tmp_path, model_workspace)
    assert main([*args, "train", "--steps", "2", "-q"]) == 0
    model = ws / "models" / "hvae"
    before = _digest(model)
    cli = [sys.executable, "-m", "bevbuild.cli", *args, "train", "--steps", "100000", "-q"]
    proc = subprocess.Popen(cli, stderr=subprocess.PIPE, text=True)
    log = staging_dir(model) / "log.jsonl"
    deadline = time.monotonic() + 240
    while not (log.is_file() and log.stat().st_size) and time.monotonic() < deadline:
        time.sleep(0.2)  # wait until it trains (the log is flushed at each checkpoint)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 130
    assert err.strip() == "interrupted; rerun to resume"
    assert _digest(model) == before
    staged = torch.load(staging_dir(model) / "checkpoint.pt", weights_only=True)
    assert staged["step"] >= 3  # past the first checkpoint (every 3 steps), where it flushed
