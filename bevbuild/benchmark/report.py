"""The benchmark's report: results.json (what was scored, on what: hashes of the model,
thresholds and datasets; per split each method's summary, docs/metrics.md), the tables read
from results.json alone (table.md in Markdown, the terminal's rich tables: the paper's Table 1
layout and a summary of the model at n = 1 against the baselines), and the report folder
(results.json, table.md, the figures and the resolved recipe, written atomically)."""

from __future__ import annotations

import json

from .predictors import BASELINES

PROTOCOL = "bevbuild-benchmark/3"


def new_results(run) -> dict:
    """results.json of a `stage.BenchmarkRun` before any split is scored."""
    from .. import __version__
    from ..metrics import best_of_n_values
    from ..model.device import runtime

    recipe, samples, scored, inputs = run.recipe, run.samples, run.scored, run.inputs
    return {
        "protocol": PROTOCOL,
        "version": __version__,
        "recipe_hash": recipe.section_hash(),
        "samples": samples,
        "n_values": best_of_n_values(samples),
        "model": scored.name,
        "predictor": scored.description,
        "queries": inputs.queries.names,
        "thresholds": {q: inputs.thresholds.tau(q) for q in inputs.queries.names},
        "downsample": scored.description.get("downsample", 1),
        "device": str(scored.device),
        "runtime": runtime(),  # the CPU kernels and threads the draws were made with
        "temperature": recipe.benchmark.temperature,
        "hashes": {
            "model": (scored.description.get("identity") or {}).get("checkpoint_hash"),
            "thresholds": inputs.thresholds_hash,
            "datasets": {},
        },
        "odometry_fallback": {},
        "splits": {},
        "batch_size": run.batch_size,
    }


def record_split(results: dict, split: str, reader, score) -> None:
    """Add a scored split (a SplitScore of `reader`'s dataset) to results.json."""
    results["downsample"] = score.downsample
    results["splits"][split] = {
        "samples": len(score.indices),
        "dataset_samples": len(reader),
        "selection": score.selection,
        "absent": score.absent,
        "odometry_fallback": reader.odometry_fallback,
        "methods": score.summary,
    }
    results["odometry_fallback"][split] = reader.odometry_fallback
    results["hashes"]["datasets"][split] = {
        "content_hash": reader.content_hash,
        "recipe_hash": reader.attrs.get("recipe_hash"),
        "samples": len(reader),
    }


def _fmt(v) -> str:
    return "—" if v is None else f"{v:.2f}"


def _baselines(results: dict) -> list[str]:
    return [b for b in BASELINES if b != results["model"]]


def table_rows(split_result: dict, queries: list[str], n_values: list[int], model: str):
    """Rows of the paper's Table 1 layout: (label, mask, [model per n], [baselines])."""
    methods = split_result["methods"]
    rows = []
    for q in [*queries, "mIoU"]:
        for mask, label in (("all", "All"), ("unobs", "Unobs.")):

            def get(m, q=q, mask=mask):
                if m is None:
                    return [None] * len(n_values)
                return m["miou"][mask] if q == "mIoU" else m["iou"][q][mask]

            row = get(methods.get(model))
            base = [get(methods.get(b))[0] for b in BASELINES if b != model]
            rows.append((q, label, row, base))
    return rows


def _set(method: dict, mask: str) -> dict:
    """A method's protocol-3 figures on a mask ({} in results.json of protocol 2)."""
    return (method.get("sample_set") or {}).get(mask) or {}


def summary_rows(results: dict) -> list[tuple]:
    """Per split and mask: mIoU of the model at n = 1, each baseline, the model at n = N and
    the gain (deterministic baselines are one draw, so n = 1 is the fair comparison), then
    the model's expected single draw, GED and Brier score (protocol 3)."""
    model = results["model"]
    rows = []
    for split, res in results["splits"].items():
        methods = res["methods"]
        for mask, label in (("all", "All"), ("unobs", "Unobs.")):
            m = methods[model]["miou"][mask]
            base = [methods[b]["miou"][mask][0] for b in _baselines(results) if b in methods]
            gain = None if m[0] is None or m[-1] is None else m[-1] - m[0]
            s = _set(methods[model], mask)
            extra = (s.get("expected_miou"), s.get("ged"), s.get("brier"))
            rows.append((split, label, m[0], *base, m[-1], gain, *extra))
    return rows


def _summary_head(results: dict) -> list[str]:
    n = results["samples"]
    some = next(iter(results["splits"].values()), {"methods": {}})["methods"]
    bases = [b for b in _baselines(results) if b in some or not some]
    return ["split", "mask", "model n = 1", *bases, f"model n = {n}", "gain",
            "model E[draw]", "GED", "Brier"]  # fmt: skip


def _summary_cells(vals: tuple) -> list[str]:
    """The summary row's cells after split and mask: mIoUs, the signed gain, E[draw] and
    the two fractions GED and Brier (three decimals)."""
    *mious, gain, expected, ged, brier = vals
    return [
        *map(_fmt, mious),
        "—" if gain is None else f"{gain:+.2f}",
        _fmt(expected),
        _fmt3(ged),
        _fmt3(brier),
    ]


SET_COLUMNS = ["n = 1", "best of N", "E[draw] ± sd", "diversity", "error", "GED",
               "spread/skill", "Brier", "ECE"]  # fmt: skip


def sample_set_rows(split_result: dict, model: str) -> list[tuple[str, str, list[str]]]:
    """Protocol 3 of one split: (method, mask, SET_COLUMNS cells) for the model and each
    baseline on All and Unobs., and each method's diversity on the cells observed in x."""
    rows = []
    methods = split_result["methods"]
    names = [model, *[b for b in BASELINES if b != model and b in methods]]
    for name in names:
        method = methods[name]
        for mask, label in (("all", "All"), ("unobs", "Unobs.")):
            s = _set(method, mask)
            miou = method["miou"][mask]
            exp, sd = s.get("expected_miou"), s.get("expected_miou_std")
            cells = [
                _fmt(miou[0]),
                _fmt(miou[-1]),
                "—" if exp is None else f"{exp:.2f} ± {sd or 0:.2f}",
                *(_fmt3(s.get(k)) for k in ("diversity", "error", "ged", "spread_skill")),
                _fmt3(s.get("brier")),
                _fmt3(s.get("ece")),
            ]
            rows.append((name, label, cells))
        observed = _set(method, "observed").get("diversity")
        rows.append((name, "observed in x", ["", "", "", _fmt3(observed), *[""] * 5]))
    return rows


def range_rows(split_result: dict, model: str) -> tuple[list[str], list[tuple]]:
    """mIoU by distance from the sensor: a head of band columns (n = 1 and best of N each)
    and (method, mask, cells) rows."""
    methods = split_result["methods"]
    names = [model, *[b for b in BASELINES if b != model and b in methods]]
    some = methods[model].get("by_range")
    if not some:
        return [], []
    n_last = some["n"][-1]
    head = []
    for lo, hi in some["bands_m"]:
        band = f"{lo:g}–{hi:g} m" if hi is not None else f"> {lo:g} m"
        head += [f"{band} n = 1", f"{band} n = {n_last}"]
    rows = []
    for name in names:
        by = methods[name].get("by_range") or {}
        for mask, label in (("all", "All"), ("unobs", "Unobs.")):
            cells = [_fmt(v) for band in by.get(mask, []) for v in band["miou"]]
            rows.append((name, label, cells))
    return head, rows


def _absent_note(res: dict) -> str:
    absent = res.get("absent", {})
    parts = [f"{', '.join(v)} ({k})" for k, v in absent.items() if v]
    if not parts:
        return ""
    return (
        "Absent (no ground-truth member in any sample; left out of mIoU, shown —): "
        + "; ".join(parts)
        + "."
    )


def markdown_table(results: dict) -> str:
    n_values = results["n_values"]
    queries = results["queries"]
    model = results["model"]
    bases = _baselines(results)
    lines = [
        f"# Benchmark of `{model}`: best of N = {results['samples']} samples"
        f" ({results.get('protocol', 'bevbuild-benchmark/2')})",
        "",
        "Pooled IoU in percent (Σ intersection / Σ union over the split) over the cells",
        "observed in x* (All) and observed in x* but not in x (Unobs.); one draw per sample,",
        "chosen jointly over the queries; definitions in docs/metrics.md.",
        "",
        "## mIoU: the model at n = 1 against the baselines, best-of-N beside it",
        "",
    ]
    head = _summary_head(results)
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join(["---"] * 2 + ["---:"] * (len(head) - 2)) + "|")
    for split, label, *vals in summary_rows(results):
        lines.append("| " + " | ".join([split, label, *_summary_cells(vals)]) + " |")
    lines += [
        "",
        "E[draw]: the expected single draw (the mean of the pooled mIoU of each draw alone);",
        "GED and Brier: lower is better. A model is generative when E[draw] is at least",
        "`nearest`'s, sampling gains, spread/skill is near 1 and its GED and Brier beat",
        "`nearest`'s and `jitter`'s; best-of-N alone proves nothing (docs/metrics.md).",
    ]
    for split, res in results["splits"].items():
        methods = res["methods"]
        lines += ["", f"## {split} ({_count(res)})", ""]
        for fallback in [res.get("odometry_fallback")] if res.get("odometry_fallback") else []:
            lines += [f"Warning: odometry fell back to ground truth for {', '.join(fallback)}.", ""]
        head = ["query", "mask", *[f"n = {n}" for n in n_values], *bases]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "|".join(["---"] * 2 + ["---:"] * (len(head) - 2)) + "|")
        for q, mask, row, base in table_rows(res, queries, n_values, model):
            name = "" if mask != "All" else f"**{q}**" if q == "mIoU" else q
            cells = [name, mask, *map(_fmt, row), *map(_fmt, base)]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
        note = _absent_note(res)
        if note:
            lines += [note, ""]
        names = [model, *bases]
        cos = [methods.get(m, {}).get("cosine", {}) for m in names]
        lines.append(
            "Mean cosine similarity (All / Unobs.): "
            + "; ".join(
                f"{m} {_fmt3(c.get('all'))} / {_fmt3(c.get('unobs'))}"
                for m, c in zip(names, cos, strict=True)
            )
            + "."
        )
        lines += ["", f"### {split}: the set of draws (protocol 3)", ""]
        head = ["method", "mask", *SET_COLUMNS]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "|".join(["---"] * 2 + ["---:"] * (len(head) - 2)) + "|")
        for name, mask, cells in sample_set_rows(res, model):
            lines.append("| " + " | ".join([name, mask, *cells]) + " |")
        band_head, band_rows = range_rows(res, model)
        if band_head:
            lines += ["", f"### {split}: mIoU by distance from the sensor", ""]
            head = ["method", "mask", *band_head]
            lines.append("| " + " | ".join(head) + " |")
            lines.append("|" + "|".join(["---"] * 2 + ["---:"] * (len(head) - 2)) + "|")
            for name, mask, cells in band_rows:
                lines.append("| " + " | ".join([name, mask, *cells]) + " |")
        lines.append("")
        lat = methods.get(model, {}).get("latency")
        if lat is not None:
            lines.append(
                f"Sampling time ({results.get('device', '?')}): {lat['one_map']:.4f} s for one"
                f" map alone; {lat['batched_per_map']:.4f} s per map drawing {lat['n']} in one"
                " batched call."
            )
    return "\n".join(lines) + "\n"


def _count(res: dict) -> str:
    n, total = res["samples"], res.get("dataset_samples", res["samples"])
    how = res.get("selection", "evenly spaced")
    return f"{n} samples" if n == total else f"{n} of {total} samples, {how}"


def _fmt3(v) -> str:
    return "—" if v is None else f"{v:.3f}"


def rich_tables(results: dict) -> list:
    """The summary (the model at n = 1 against the baselines) and the table of each split."""
    from rich.markup import escape
    from rich.table import Table

    n_values = results["n_values"]
    model = results["model"]
    out = []
    summary = Table(
        title=f"mIoU (%): {model!r} at n = 1 against the baselines; best-of-N beside it"
    )
    for k, name in enumerate(_summary_head(results)):
        summary.add_column(escape(name), justify="left" if k < 2 else "right")  # E[draw]
    for split, label, *vals in summary_rows(results):
        summary.add_row(split, label, *_summary_cells(vals))
    out.append(summary)
    for split, res in results["splits"].items():
        t = Table(title=f"{split}: IoU (%) best of n, {model!r} ({_count(res)})")
        t.add_column("query")
        t.add_column("mask")
        for n in n_values:
            t.add_column(str(n), justify="right")
        for b in _baselines(results):
            t.add_column(b, justify="right", style="dim")
        for q, mask, row, base in table_rows(res, results["queries"], n_values, model):
            style = "bold" if q == "mIoU" else None
            end = mask == "Unobs."
            label = q if mask == "All" else ""
            t.add_row(label, mask, *map(_fmt, row), *map(_fmt, base), style=style, end_section=end)
        out.append(t)
    return out


def write_report(directory, run, results, figures, table, unconditional=None) -> None:
    """The report folder of a `stage.BenchmarkRun`: results.json, table.md, the figures
    (`figures`: each split's examples; `table`: the counts' embedding table, for one PCA
    basis) and the resolved recipe, written atomically."""
    from ..atomic import atomic_dir, write_text
    from ..pca_colours import pca_basis
    from .figures import write_curves, write_qualitative, write_reliability, write_unconditional

    recipe, inputs = run.recipe, run.inputs

    with atomic_dir(directory) as tmp:
        # Strict JSON: an undefined value is null, never NaN (a ValueError here is a bug).
        write_text(tmp / "results.json", json.dumps(results, indent=2, allow_nan=False) + "\n")
        write_text(tmp / "table.md", markdown_table(results))
        recipe.write_resolved(tmp)
        basis = pca_basis(table, figures)
        for split, res in results["splits"].items():
            write_curves(tmp / f"curves-{split}.png", split, res, results)
            write_reliability(tmp / f"reliability-{split}.png", split, res, results)
            if figures.get(split):
                write_qualitative(
                    tmp / f"samples-{split}.png", split, figures[split], basis, inputs, results
                )
        if unconditional is not None:
            write_unconditional(tmp / "unconditional.png", unconditional, basis, inputs)
