"""Dispatch `bevbuild validate` on what a path holds."""

from __future__ import annotations

from pathlib import Path


def validate_path(path: Path, progress: bool = False) -> tuple[str, list[str]]:
    """(kind, problems) for a log folder or a BEV dataset (`progress`: a bar over a dataset's
    samples, every chunk of which is read)."""
    if (path / "meta.json").exists() or (path / "points.parquet").exists():
        from .logs import validate_log

        return "bevbuild-log/1 sequence", validate_log(path)
    if (path / "zarr.json").exists():
        from .dataset import validate_dataset

        return "bevbuild-bev/1 dataset", validate_dataset(path, progress=progress)
    return "path", [f"{path}: neither a bevbuild-log/1 sequence (meta.json) nor a zarr dataset"]
