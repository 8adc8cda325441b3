"""`bevbuild train` and `load_predictor`: outputs, exact resume, skips, data order, bad input."""

from __future__ import annotations

import json

import pytest
import torch
from fixtures.model import (
    model_pairs,
)

from bevbuild.errors import BevbuildError
from bevbuild.model import load_predictor
from bevbuild.model.config import TINY
from bevbuild.model.data import StepBatches, epoch_order
from bevbuild.model.trainer import TrainOptions, fit

LOSS_KEYS = ("loss", "elbo", "cos_distance", "kl_prior", "kl_pm", "grad_norm", "skipped")

pytestmark = pytest.mark.usefixtures("model_one_thread")


def _quiet(**options) -> TrainOptions:
    """Training options without a progress bar."""
    return TrainOptions(progress=False, **options)


def _log(model_dir):
    return [json.loads(line) for line in (model_dir / "log.jsonl").read_text().splitlines()]


def test_step_batches_cover_each_epoch_and_restart_anywhere():
    n, b = 10, 4
    sampler = StepBatches(n, b, seed=1)
    it = iter(sampler)
    first = [next(it) for _ in range(5)]  # 20 positions = two epochs
    flat = sum(first, [])
    assert sorted(flat[:10]) == list(range(10)) and sorted(flat[10:]) == list(range(10))
    assert flat[:10] == epoch_order(n, 1, 0).tolist()
    assert flat[:10] != flat[10:]
    restarted = iter(StepBatches(n, b, seed=1, start=3))
    assert next(restarted) == first[3] and next(restarted) == first[4]
    assert StepBatches(n, b, seed=2).batch(0) != first[0]


def test_fit_writes_model_dir(tmp_path):
    ds = model_pairs(4, 16)
    out = fit(tmp_path / "m", TINY, ds, _quiet(steps=5, seed=0, checkpoint_every=2))
    names = {p.name for p in out.iterdir()}
    assert {"checkpoint.pt", "model.json", "log.jsonl", "curves.png"} <= names
    assert not [n for n in names if ".tmp-" in n]
    records = _log(out)
    assert [r["step"] for r in records] == [1, 2, 3, 4, 5]
    for r in records:
        assert set(LOSS_KEYS) <= set(r)
        assert r["kl_prior"] >= 0 and r["kl_pm"] >= 0
        assert r["elbo"] == pytest.approx(r["cos_distance"] + r["kl_prior"], abs=1e-5)
    assert records[0]["lr"] < records[-1]["lr"] == TINY.lr  # warm-up over 5 steps
    meta = json.loads((out / "model.json").read_text())
    assert meta["config"]["name"] == "tiny" and meta["step"] == 5
    assert meta["dataset"] == {
        "dim": 384, "grid_size": 16, "input_mode": "counts", "num_classes": 29, "samples": 4
    }  # fmt: skip
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_resume_continues_exactly(tmp_path):
    """On the CPU with a fixed seed, 4 steps + resume to 8 equals 8 steps in one go: the same
    loss sequence and the same final weights."""
    ds = model_pairs(6, 16, seed=2)
    kw = {"progress": False, "seed": 4, "checkpoint_every": 100}
    whole = fit(tmp_path / "whole", TINY.replace(batch_size=4), ds, TrainOptions(steps=8, **kw))
    part = fit(tmp_path / "part", TINY.replace(batch_size=4), ds, TrainOptions(steps=4, **kw))
    # A line past the checkpoint (an interrupted run) must not survive the resume.
    with open(part / "log.jsonl", "a") as f:
        f.write(json.dumps({"step": 5, "loss": 123.0}) + "\n")
    fit(part, TINY.replace(batch_size=4), ds, TrainOptions(steps=8, resume=True, **kw))
    a, b = _log(whole), _log(part)
    assert [r["step"] for r in b] == list(range(1, 9))
    for ra, rb in zip(a, b, strict=True):
        assert {k: ra[k] for k in LOSS_KEYS} == {k: rb[k] for k in LOSS_KEYS}
    sa = torch.load(whole / "checkpoint.pt", weights_only=True)
    sb = torch.load(part / "checkpoint.pt", weights_only=True)
    for key in sa["ema"]:
        assert torch.equal(sa["ema"][key], sb["ema"][key]), key
    assert sa["model_hash"] == sb["model_hash"]


def test_updates_at_or_above_the_skip_threshold_are_skipped(tmp_path):
    """A skip threshold below every gradient norm: nothing is learned, and the log says so."""
    ds = model_pairs(4, 16)
    cfg = TINY.replace(grad_clip=1e-4, skip_threshold=2e-4)
    out = fit(tmp_path / "m", cfg, ds, _quiet(steps=4, seed=0))
    records = _log(out)
    assert all(r["skipped"] for r in records)
    assert records[-1]["skip_rate"] == 1.0
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    torch.manual_seed(0)
    from bevbuild.model.vdvae import HVAE

    fresh = HVAE(cfg, ds.embedding_table).state_dict()
    for key, value in ckpt["model"].items():
        assert torch.equal(value, fresh[key]), key
    assert json.loads((out / "model.json").read_text())["skip_rate"] == 1.0


def test_predictor_samples_from_the_trained_model(tmp_path):
    ds = model_pairs(4, 16)
    out = fit(tmp_path / "m", TINY, ds, _quiet(steps=3, seed=0))
    pred = load_predictor(out, device="cpu")
    assert (pred.input_mode, pred.downsample, pred.grid_size, pred.dim) == ("counts", 1, 16, 384)
    assert len(pred.model_hash) == 16
    present = torch.stack([ds[i][0] for i in range(2)])
    draws = pred.sample(present, 5)
    assert draws.shape == (2, 5, 384, 16, 16) and draws.dtype == torch.float32
    assert torch.allclose(draws.norm(dim=2), torch.ones(2, 5, 16, 16), atol=1e-5)
    assert pred.unconditional(3, temperature=0.5).shape == (3, 384, 16, 16)
    with pytest.raises(BevbuildError, match="this model reads"):
        pred.sample(torch.zeros(1, 384, 16, 16), 1)


def test_resume_with_another_config_is_refused(tmp_path):
    ds = model_pairs(4, 16)
    out = fit(tmp_path / "m", TINY, ds, _quiet(steps=2, seed=0))
    with pytest.raises(BevbuildError, match="other values"):
        fit(out, TINY.replace(zdim=8), ds, _quiet(steps=4, resume=True))
    # When to stop is not part of what was trained: a new iteration count resumes.
    fit(out, TINY.replace(iterations=3), ds, _quiet(resume=True))
    assert [r["step"] for r in _log(out)] == [1, 2, 3]


def test_corrupt_or_missing_checkpoint_is_one_line_error(tmp_path):
    ds = model_pairs(4, 16)
    out = fit(tmp_path / "m", TINY, ds, _quiet(steps=2, seed=0))
    (out / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(BevbuildError, match="corrupt checkpoint") as err:
        load_predictor(out)
    assert "\n" not in str(err.value)
    with pytest.raises(BevbuildError, match="corrupt checkpoint"):
        fit(out, TINY, ds, _quiet(steps=4, resume=True))
    with pytest.raises(BevbuildError, match="no trained model"):
        load_predictor(tmp_path / "nothing")


def test_class_balance_weights_come_from_the_dataset_and_travel_with_the_model(tmp_path):
    """`class_balance` = p: the weights are freq^-p of the training x*'s observed cells (each
    cell split over its classes by point share), mean cell weight 1; the checkpoint and the
    predictor carry them, and a resume keeps them."""
    import numpy as np

    ds = model_pairs(6, 16, seed=3)
    cfg = TINY.replace(class_balance=0.5)
    out = fit(tmp_path / "m", cfg, ds, _quiet(steps=2, seed=0))
    freq = np.zeros(ds.num_classes)
    for i in range(len(ds)):
        f = ds[i][1].numpy()  # (C, H, W) scaled counts
        total = f.sum(0)
        seen = total > 0
        freq += (f[:, seen] / total[seen]).sum(1) / seen.sum()
    freq /= len(ds)
    present = freq > 0
    want = np.where(present, np.maximum(freq, 1e-12) ** -0.5, 0.0)
    want[~present] = want[present].max()
    want = np.minimum(want, want[present].min() * 100.0)
    want /= (freq * want).sum()
    got = torch.load(out / "checkpoint.pt", weights_only=True)["ema"]["class_weights"]
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-4)
    assert (freq * got.numpy()).sum() == pytest.approx(1.0, rel=1e-4)
    assert torch.equal(load_predictor(out, "cpu").model.class_weights, got)
    fit(out, cfg, ds, _quiet(steps=3, seed=0, resume=True))
    again = torch.load(out / "checkpoint.pt", weights_only=True)["model"]["class_weights"]
    assert torch.equal(again, got)
