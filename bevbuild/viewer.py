"""`bevbuild view`: logs and datasets as rerun recordings (rerun-sdk, the optional extra
`view`), saved to an .rrd file or streamed to a spawned viewer.

- A log (`bevbuild-log/1`): every sweep's points in the world, coloured by class, on the
  timelines `frame` and `time`, the sensor's pose per frame (`world/sensor`), and the
  trajectories: ground truth (`world/trajectory/ground_truth`) and, when asked, the
  estimate of the accumulate stage's own odometry (`world/trajectory/estimated`).
- A dataset (`bevbuild-bev/1`): per sample (timeline `sample`) x (`bev/x`) and x* (`bev/x_star`)
  as class images (each cell's majority class, or its most similar h* for dense maps; heading
  up, as stored) and, with a predictor, its draws (`bev/draws/k`) classed the same way.

Colours and names come from the taxonomy (an `AnnotationContext`: the viewer's legend); cells
with no point are the extra class `unobserved`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import BevbuildError

APP_ID = "bevbuild"
UNOBSERVED = "unobserved"


def rerun():
    """The rerun module, or a one-line error saying how to install it."""
    try:
        import rerun as rr
    except ImportError:
        raise BevbuildError(
            "rerun-sdk is not installed: pip install 'bevbuild[view]'", "bevbuild view"
        ) from None
    return rr


def open_recording(save: Path | None, name: str):
    """A recording stream writing `save` (an .rrd file, its folder made if missing), or
    streaming to a spawned viewer, which needs a display."""
    import os
    import sys

    rr = rerun()
    if save is None and sys.platform.startswith("linux"):
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise BevbuildError(
                "no display to show a viewer on: write a recording with --save FILE.rrd",
                "bevbuild view",
            )
    rec = rr.RecordingStream(APP_ID, recording_id=name)
    if save is not None:
        from .lock import check_writable

        check_writable(save.parent)
        save.parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(save))
    else:
        rec.spawn()
    return rec


def unobserved_id(tax) -> int:
    """The class id that marks cells with no point: one past the taxonomy's largest."""
    return int(tax.ids.max()) + 1


def legend(tax):
    """The taxonomy as rerun's annotation context: id -> name and colour (plus unobserved)."""
    rr = rerun()
    infos = [
        rr.AnnotationInfo(id=c.id, label=c.name, color=tuple(int(v) for v in c.color))
        for c in tax.classes
    ]
    infos.append(rr.AnnotationInfo(id=unobserved_id(tax), label=UNOBSERVED, color=(0, 0, 0)))
    return rr.AnnotationContext(infos)


def point_classes(frame, tax) -> np.ndarray:
    """(N,) class ids of a log frame's points: its labels, or the most similar h* of an
    open-vocabulary log's embeddings."""
    if frame.label is not None:
        return frame.label.astype(np.uint16)
    emb = frame.embedding.astype(np.float32)
    rows = np.argmax(emb @ tax.embedding_table.T, axis=1)
    return tax.ids[rows].astype(np.uint16)


def record_log(rec, log, tax, every: int = 1, estimate: np.ndarray | None = None) -> int:
    """Every `every`-th sweep of `log` (a LogReader) into `rec`; returns the frames logged."""
    rr = rerun()
    rec.log("world", legend(tax), static=True)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if log.has_poses:
        rec.log(
            "world/trajectory/ground_truth",
            rr.LineStrips3D([log.poses[:, :3, 3]], colors=[(40, 200, 40)], radii=0.15),
            static=True,
        )
    if estimate is not None:
        rec.log(
            "world/trajectory/estimated",
            rr.LineStrips3D([estimate[:, :3, 3]], colors=[(230, 60, 40)], radii=0.15),
            static=True,
        )
    logged = 0
    for i in range(0, len(log), every):
        frame = log[i]
        rec.set_time("frame", sequence=int(frame.frame))
        rec.set_time("time", duration=float(frame.timestamp - log.timestamps[0]))
        pose = frame.pose if frame.pose is not None else np.eye(4)
        rec.log("world/sensor", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        rec.log(
            "world/sensor/points",
            rr.Points3D(frame.xyz, class_ids=point_classes(frame, tax), radii=0.05),
        )
        logged += 1
    return logged


def class_image(counts_or_emb: np.ndarray, tax, counts: bool) -> np.ndarray:
    """(H, W) uint16 class ids of a map: majority class (counts) or most similar h* (dense);
    cells with no point get `unobserved_id`."""
    if counts:
        seen = counts_or_emb.sum(-1) > 0
        rows = counts_or_emb.argmax(-1)
    else:
        seen = np.linalg.norm(counts_or_emb, axis=-1) > 0
        rows = (counts_or_emb @ tax.embedding_table.T).argmax(-1)
    out = tax.ids[rows].astype(np.uint16)
    out[~seen] = unobserved_id(tax)
    return out


def draw_maps(predictor, present: np.ndarray, n: int) -> np.ndarray:
    """(n, H, W, D) float32 draws of `predictor` given x (H, W, D), at the dataset's grid (a
    predictor working f times coarser gets x pooled by f and its draws upsampled)."""
    import torch

    from .benchmark.predictors import device_of, downsample_of
    from .benchmark.scoring import sum_pool, upsample

    f = downsample_of(predictor)
    x = torch.from_numpy(np.ascontiguousarray(present.transpose(2, 0, 1)))[None].float()
    x = sum_pool(x, f)
    x = x / x.norm(dim=1, keepdim=True).clamp_min(1e-12)
    draws = predictor.sample(x.to(device_of(predictor)), n)
    draws = upsample(torch.as_tensor(draws).float().cpu()[0], f)  # (n, D, H, W)
    return draws.numpy().transpose(0, 2, 3, 1)


def record_dataset(
    rec, store, tax, indices, predictor=None, draws: int = 0, root: str = "bev"
) -> int:
    """Samples `indices` of `store` (a BevStore) into `rec` under `root`: x, x* and `draws`
    draws of `predictor` as class images; returns the samples logged."""
    rr = rerun()
    counts = store.attrs.get("mode", "counts") == "counts"
    rec.log(root, legend(tax), static=True)
    for i in indices:
        info = store.sample_info(i)
        rec.set_time("sample", sequence=int(i))
        raw_present, raw_future = store.counts(i) if counts else store.embeddings(i)
        rec.log(f"{root}/x", rr.SegmentationImage(class_image(raw_present, tax, counts)))
        rec.log(f"{root}/x_star", rr.SegmentationImage(class_image(raw_future, tax, counts)))
        rec.log(f"{root}/info", rr.TextDocument(f"{info['sequence']} frame {info['frame']}"))
        if predictor is not None and draws:
            present, _ = store.embeddings(i)
            for k, draw in enumerate(draw_maps(predictor, present, draws)):
                image = rr.SegmentationImage(class_image(draw, tax, False))
                rec.log(f"{root}/draws/{k}", image)
    return len(indices)


def predictor_of(spec: str, ws):
    """A benchmark predictor by spec, or a trained model's folder (models/NAME)."""
    path = Path(spec)
    if not path.is_dir() and (ws.root / spec).is_dir():
        path = ws.root / spec
    if path.is_dir() and ":" not in spec:
        from .model.predictor import HVAEPredictor, load_predictor

        return HVAEPredictor(load_predictor(path))
    from .benchmark.predictors import resolve_predictor

    return resolve_predictor(spec)


def record_report(rec, report: Path, ws) -> int:
    """A benchmark report's samples into `rec`: per scored split (`bev/<split>`), the samples
    it scored, x, x* and as many fresh draws of its predictor as it drew (a report keeps its
    scores, not its draws: a sampling model draws anew). Returns the samples logged."""
    import json

    from .benchmark.inputs import SplitReader, scored_indices
    from .dataset import open_dataset
    from .recipe import load_recipe
    from .sample_figure import dataset_taxonomy

    path = report / "results.json"
    try:
        results = json.loads(path.read_text())
        described, splits, draws = results["predictor"], results["splits"], results["samples"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BevbuildError(f"not a benchmark report's results.json ({exc})", path) from None
    recipe = load_recipe(report / "recipe.toml")
    identity = described.get("identity") or {}
    if identity.get("kind") == "bevbuild-hvae":
        predictor = predictor_of(str(ws.model(identity["model"])), ws)
    else:
        predictor = predictor_of(str(described["name"]), ws)
    logged = 0
    for split in splits:
        store = open_dataset(ws.dataset(split))
        tax = dataset_taxonomy(store)
        if tax is None:
            raise BevbuildError(f"taxonomy {store.attrs.get('taxonomy')!r} is not installed", path)
        indices = scored_indices(split, SplitReader(ws.dataset(split)), recipe)
        logged += record_dataset(rec, store, tax, indices, predictor, draws, f"bev/{split}")
    return logged


def estimated_poses(log_path: Path, method: str, tax) -> np.ndarray:
    """The poses the accumulate stage's odometry (`method`: kiss-icp or open3d) estimates for
    a log, in the log's world (the first frame at its ground-truth pose)."""
    from .accumulate.odometry import OdometryJob
    from .accumulate.work import odometry_task

    job = OdometryJob(
        name=log_path.name,
        log=str(log_path),
        method=method,
        num_classes=len(tax),
        taxonomy=tax.name,
        filter_dynamic=False,
        max_per_class=1000,
        seed=0,
    )
    return np.asarray(odometry_task(job)["estimate"])
