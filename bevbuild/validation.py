"""Dispatch `bevbuild validate` on what a path holds."""

from __future__ import annotations

from pathlib import Path

from .store_reads import zarr_attributes

ZARR_FORMATS = ("bevbuild-bev/1", "bevbuild-pred/1", "bevbuild-inputs/1")


def zarr_format(path: Path) -> tuple[str | None, str | None]:
    """(the format attribute of the zarr group at `path`, why zarr.json cannot be read)."""
    try:
        value = zarr_attributes(path).get("format")
    except (OSError, ValueError) as exc:
        return None, f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}"
    return (value if isinstance(value, str) else None), None


def validate_path(path: Path, progress: bool = False) -> tuple[str, list[str]]:
    """(kind, problems) for a log folder or a BEV dataset (`progress`: a bar over a dataset's
    samples, every chunk of which is read). A zarr store of no known format (or whose
    zarr.json does not parse) is a "zarr store", never called a dataset."""
    if (path / "meta.json").exists() or (path / "points.parquet").exists():
        from .logs import validate_log

        return "bevbuild-log/1 sequence", validate_log(path)
    if (path / "zarr.json").exists():
        from .dataset import FORMAT, validate_dataset

        found, error = zarr_format(path)
        if error is not None:
            return "zarr store", [f"{path}: unreadable zarr.json ({error})"]
        if found == FORMAT:
            return f"{FORMAT} dataset", validate_dataset(path, progress=progress)
        known = ", ".join(ZARR_FORMATS)
        return "zarr store", [f"{path}: format attribute is {found!r}, not one of {known}"]
    return "path", [f"{path}: neither a bevbuild-log/1 sequence (meta.json) nor a zarr dataset"]
