"""What a run reports: `log.jsonl` (one record per step) and the progress bar's line."""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path


def read_log(path: Path, upto: int) -> list[dict]:
    """The records of the log at `path` up to step `upto` (what a resume keeps)."""
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            rec = json.loads(line)
            if rec.get("step", 0) <= upto:
                records.append(rec)
    return records


def step_record(state, values: dict, grad_norm: float, skipped: bool, lr: float, kl_w: float):
    """The log line of the step just counted in `state` (a TrainState)."""
    return {
        "step": state.step,
        **{k: round(v, 7) for k, v in values.items()},
        "grad_norm": round(grad_norm, 5) if math.isfinite(grad_norm) else None,
        "skipped": skipped,
        "skip_rate": round(state.skipped / state.step, 5),
        "lr": lr,
        "kl_weight": kl_w,
        "time_s": round(state.elapsed_s, 3),
    }


def progress_bar(enabled: bool, target: float, start: int):
    """The started bar (a quiet stand-in when not `enabled`) and its task."""
    from ..progress import bar as make_bar

    bar = make_bar(enabled)
    total = None if math.isinf(target) else int(target)
    task = bar.add_task("train", total=total, completed=start)
    bar.start()
    return bar, task


def progress_line(record: dict) -> str:
    """The bar's description after a step."""
    return (
        f"train  loss {record['loss']:.4f}"
        f"  cos {record['cos_distance']:.4f}  skip {record['skip_rate']:.1%}"
    )
