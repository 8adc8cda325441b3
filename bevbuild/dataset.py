"""The BEV dataset format `bevbuild-bev/1`: a zarr v3 group per split, `WORKSPACE/bev/<split>.zarr`.

Arrays (N samples, H = W = grid_size, C classes, D embedding dimension):
- `present`, `future`: (N, H, W, C) uint16 per-cell class counts of x (past->present) and x*
  (past->future), chunk = one sample, zstd. Open-vocabulary stores hold `present_emb`,
  `future_emb` (N, H, W, D) float16 unit vectors instead (zero = unobserved).
- `embedding_table` (C, D) float32: the taxonomy's h*, rows in taxonomy order.
- per sample: `sequence_index` int32 (into attrs `sequences`), `frame` int32 (present frame
  id), `pose` (4, 4) float64 (present sensor pose in world), `augmentation` (6,) float32
  `[rotation_rad, tx_m, ty_m, zoom, warp_x, warp_y]`, `copy` int16 (0 = original).

Attributes: `format`, `mode` ("counts" | "dense"), `grid_size`, `resolution_m`, `taxonomy`,
`class_names`, `embedding_model`, `dim`, `split`, `sequences`, `recipe`, `recipe_hash`,
`version`, and what the accumulation did (`odometry`, `filters`, `samples`).

The cell embedding of a counts store is the paper's normalised mean of its points' h*:
normalise(counts @ E). docs/formats.md is the full description.

Every array carries dimension names and attributes (units, the augmentation's column names:
`map_meta`, `SAMPLE_ARRAY_META`), so `xarray.open_zarr` reads a store as one Dataset.

A format, so no torch here: the torch Dataset is `bevbuild.torch_dataset.TorchDataset`
(`bevbuild.TorchDataset`), the public reader `bevbuild.records` (`bevbuild.open_dataset`).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

from .cell_embedding import counts_to_embedding
from .errors import BevbuildError

FORMAT = "bevbuild-bev/1"
MODES = ("counts", "dense")
SAMPLE_ARRAYS = {
    "sequence_index": ("int32", ()),
    "frame": ("int32", ()),
    "pose": ("float64", (4, 4)),
    "augmentation": ("float32", (6,)),
    "copy": ("int16", ()),
}
AUGMENTATION_COLUMNS = ["rotation_rad", "tx_m", "ty_m", "zoom", "warp_x", "warp_y"]
# What each array is, in its own zarr.json: dimension names (one name, one length, across the
# group, so xarray.open_zarr reads it as one Dataset) and attributes (units, column names).
SAMPLE_ARRAY_META = {
    "sequence_index": (("sample",), {"description": "index into the attribute 'sequences'"}),
    "frame": (("sample",), {"description": "the present frame's id in its sequence's log"}),
    "pose": (
        ("sample", "pose_row", "pose_col"),
        {"description": "present sensor pose, sensor to world, row-major 4x4", "units": "m"},
    ),
    "augmentation": (
        ("sample", "augmentation_param"),
        {
            "description": "the transform of an augmented copy; [0, 0, 0, 1, 0, 0] = none",
            "columns": AUGMENTATION_COLUMNS,
            "column_units": ["rad", "m", "m", "1", "m", "m"],
        },
    ),
    "copy": (("sample",), {"description": "0: the original sample; 1..K: its augmented copies"}),
}


def map_meta(mode: str, name: str) -> tuple[tuple[str, ...], dict]:
    """The dimension names and attributes of a map array (`present`, `future` or their dense
    `_emb` twins) of a store of `mode`."""
    what = "x (past to present)" if name.startswith("present") else "x* (past to future)"
    if mode == "counts":
        attrs = {"description": f"{what}: points per cell and class", "units": "points"}
        return ("sample", "row", "col", "class"), attrs
    attrs = {"description": f"{what}: unit cell embeddings, zero where unobserved", "units": "1"}
    return ("sample", "row", "col", "dim"), attrs


REQUIRED_ATTRS = {
    "format": str,
    "mode": str,
    "grid_size": int,
    "resolution_m": (int, float),
    "taxonomy": str,
    "class_names": list,
    "embedding_model": str,
    "dim": int,
    "split": str,
    "sequences": list,
    "recipe": dict,
    "recipe_hash": str,
    "version": str,
}
IDENTITY_AUGMENTATION = np.array([0, 0, 0, 1, 0, 0], np.float32)


def map_names(mode: str) -> tuple[str, str]:
    return ("present", "future") if mode == "counts" else ("present_emb", "future_emb")


# ---- writing -------------------------------------------------------------------------------


def create_store(
    path: str | Path,
    *,
    n: int,
    grid: int,
    mode: str,
    embedding_table: np.ndarray,
    attrs: dict[str, Any],
):
    """Create the group and its arrays at `path` (a temporary folder: the caller renames it).

    The maps stay unwritten (zero) until `write_maps`; per-sample arrays are written whole by
    `write_sample_arrays`.
    """
    import zarr
    from zarr.codecs import ZstdCodec

    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}")
    group = zarr.open_group(str(path), mode="w", zarr_format=3)
    c, d = embedding_table.shape
    depth, dtype = (c, "uint16") if mode == "counts" else (d, "float16")
    for name in map_names(mode):
        group.create_array(
            name,
            shape=(n, grid, grid, depth),
            chunks=(1, grid, grid, depth),
            dtype=dtype,
            compressors=ZstdCodec(level=3),
            fill_value=0,
            chunk_key_encoding={"name": "default", "separator": "."},  # one file per sample
            dimension_names=map_meta(mode, name)[0],
            attributes=map_meta(mode, name)[1],
        )
    group.create_array(
        "embedding_table",
        data=np.asarray(embedding_table, np.float32),
        dimension_names=("class", "dim"),
        attributes={"description": "the class embeddings h*, rows in class_names order"},
    )
    for name, (dt, shape) in SAMPLE_ARRAYS.items():
        dims, meta = SAMPLE_ARRAY_META[name]
        group.create_array(
            name,
            shape=(n, *shape),
            dtype=dt,
            chunks=(max(n, 1), *shape),
            dimension_names=dims,
            attributes=meta,
        )
    group.attrs.update({"format": FORMAT, "mode": mode, "grid_size": grid, **attrs})
    return group


class MapWriter:
    """Writes samples start..start+n of both maps (any process, disjoint rows).

    The store's layout is fixed by `create_store` (one sample per chunk, codecs bytes
    little-endian + zstd, chunk keys `c.<i>.0.0.0`), so a chunk is written as the file zarr
    itself would write, zstd of its little-endian bytes, without zarr's generic write path
    (benchmarks/README.md). Other layouts go through zarr.
    """

    def __init__(self, path: str | Path):
        import zarr

        from .store_reads import zarr_metadata

        self.path = Path(path)
        group = zarr.open_group(str(path), mode="r+")
        self._names = map_names(group.attrs["mode"])
        self._arrays = [group[n] for n in self._names]
        self._direct = None
        meta = zarr_metadata(self.path / self._names[0])
        codecs = [(c["name"], c.get("configuration", {})) for c in meta["codecs"]]
        key = meta["chunk_key_encoding"]
        if (
            key == {"name": "default", "configuration": {"separator": "."}}
            and meta["chunk_grid"]["configuration"]["chunk_shape"][0] == 1
            and list(meta["chunk_grid"]["configuration"]["chunk_shape"][1:])
            == list(meta["shape"][1:])
            and len(codecs) == 2
            and codecs[0] == ("bytes", {"endian": "little"})
            and codecs[1][0] == "zstd"
            and not codecs[1][1].get("checksum", False)
            and meta["fill_value"] == 0
        ):
            from numcodecs import Zstd

            self._direct = (Zstd(level=int(codecs[1][1].get("level", 3))), meta["data_type"])

    def write(self, start: int, present: np.ndarray, future: np.ndarray) -> None:
        if self._direct is None:
            for arr, maps in zip(self._arrays, (present, future), strict=True):
                arr[start : start + len(maps)] = maps
            return
        codec, dtype = self._direct
        little = np.dtype(dtype).newbyteorder("<")
        for name, maps in zip(self._names, (present, future), strict=True):
            for k, m in enumerate(maps):
                if not m.any():
                    continue  # an all-fill chunk is not stored (zarr reads it as zeros)
                blob = codec.encode(np.ascontiguousarray(m, dtype=little))  # (no bytes copy)
                (self.path / name / f"c.{start + k}.0.0.0").write_bytes(blob)


def write_sample_arrays(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    import zarr

    group = zarr.open_group(str(path), mode="r+")
    for name, (dt, _) in SAMPLE_ARRAYS.items():
        values = np.asarray(arrays[name], dtype=dt)
        if len(values):
            group[name][...] = values


# ---- reading -------------------------------------------------------------------------------


def _open_group(path: Path):
    import zarr

    if not (path / "zarr.json").is_file():
        raise BevbuildError(
            f"not a {FORMAT} dataset (no zarr.json); run `bevbuild accumulate`", path
        )
    try:
        group = zarr.open_group(str(path), mode="r")
    except Exception as exc:  # zarr raises several types for a broken store
        raise BevbuildError(f"cannot open zarr group: {exc}", path) from None
    if group.attrs.get("format") != FORMAT:
        raise BevbuildError(f"format attribute is not {FORMAT!r}", path)
    return group


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return f"{type(exc).__name__}: {text[:200]}"


def _read(path: Path, name: str, array, index=Ellipsis) -> np.ndarray:
    """array[index] (a sample, or all of it) as numpy, its chunk files checked first (regular
    files no larger than a chunk: `store_reads`); a chunk that does not decode is one line
    naming store and array."""
    from .store_reads import check_chunk_files, whole

    block = whole(array)
    if index is not Ellipsis:
        block = ((index, index + 1), *block[1:])
    check_chunk_files(array, path / name, block, name, "", path, required=False)
    try:
        return np.asarray(array[index])
    except Exception as exc:  # zarr and its codecs raise many types for a damaged chunk
        where = "" if index is Ellipsis else f" sample {index}"
        raise BevbuildError(
            f"array {name!r}{where}: unreadable chunk ({_one_line(exc)}); "
            "`bevbuild validate` lists every damaged chunk",
            path,
        ) from None


def _open_arrays(group, path: Path, mode: str) -> tuple[dict[str, Any], list[str]]:
    """The arrays a store of `mode` needs, by name, and one line per array that is missing or
    whose zarr.json does not parse (a mode attribute that names the other mode's arrays says
    so)."""
    arrays: dict[str, Any] = {}
    problems: list[str] = []
    for name in (*map_names(mode), "embedding_table", *SAMPLE_ARRAYS):
        meta = path / name / "zarr.json"
        try:
            arrays[name] = group[name]
            continue
        except Exception as exc:  # KeyError when absent; JSON/metadata errors when damaged
            error = exc
        if meta.is_file():
            problems.append(f"array {name!r}: unreadable zarr.json ({_one_line(error)})")
            continue
        hint = ""
        other = next((m for m in MODES if m != mode), None)
        if name in map_names(mode) and (path / map_names(other)[0]).is_dir():
            hint = f" (attribute 'mode' is {mode!r}, but the store holds the arrays of {other!r})"
        problems.append(f"missing array {name!r}{hint}")
    return arrays, problems


def _layout_problems(
    arrays: dict[str, Any], mode: str, grid: int, table_shape: tuple[int, int]
) -> list[str]:
    """Shapes and dtypes: both maps (N, grid, grid, depth) of the mode's dtype with the same N,
    depth = C (counts) or D (dense) of the embedding table, per-sample arrays of length N."""
    c, d = table_shape
    depth, dtype = (c, np.uint16) if mode == "counts" else (d, np.float16)
    p_name, f_name = map_names(mode)
    problems = []
    for name in (p_name, f_name):
        arr = arrays[name]
        if arr.dtype != dtype or arr.ndim != 4 or tuple(arr.shape[1:]) != (grid, grid, depth):
            want = f"{np.dtype(dtype)} (N, {grid}, {grid}, {depth})"
            problems.append(f"array {name!r} is {arr.dtype} {arr.shape}, expected {want}")
    if problems:
        return problems
    n, n_f = arrays[p_name].shape[0], arrays[f_name].shape[0]
    if n != n_f:
        return [
            f"arrays {p_name!r} ({n} samples) and {f_name!r} ({n_f} samples) hold different "
            "numbers of samples"
        ]
    for name, (dt, shape) in SAMPLE_ARRAYS.items():
        arr = arrays[name]
        if arr.dtype != np.dtype(dt) or tuple(arr.shape) != (n, *shape):
            problems.append(
                f"array {name!r} is {arr.dtype} {arr.shape}, expected {dt} {(n, *shape)}"
            )
    return problems


def _chunk_problems(arrays: dict[str, Any], mode: str) -> list[str]:
    """A map not stored one sample per chunk (what every reader decodes a sample by)."""
    return [
        f"array {name!r} chunks are {arrays[name].chunks}, expected one sample per chunk"
        for name in map_names(mode)
        if tuple(arrays[name].chunks) != (1, *arrays[name].shape[1:])
    ]


def _budget_problems(arrays: dict[str, Any], path: Path) -> list[str]:
    """What reading a sample of a map, or a per-sample array or the table whole, decodes,
    from the metadata alone (`store_reads.check_read`)."""
    from .store_reads import check_read

    problems = []
    for name, arr in arrays.items():
        block = (1, *arr.shape[1:]) if arr.ndim == 4 else tuple(arr.shape)
        try:
            check_read(arr, name, block, "", path)
        except BevbuildError as exc:
            problems.append(exc.message)
    return problems


class BevStore:
    """Read access to a `bevbuild-bev/1` dataset; `open_dataset(path)` makes one.

    Opening checks what every reader relies on (the mode, each array present with readable
    metadata, shapes and dtypes consistent); a chunk that does not decode is a BevbuildError
    naming the store, the array and the sample when it is read.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.group = _open_group(self.path)
        self.attrs: dict[str, Any] = dict(self.group.attrs)
        self.mode: str = self.attrs.get("mode", "counts")
        if self.mode not in MODES:
            raise BevbuildError(
                f"attribute 'mode' is {self.mode!r}, not one of {', '.join(MODES)}", self.path
            )
        grid = self.attrs.get("grid_size")
        if not isinstance(grid, int) or isinstance(grid, bool) or grid <= 0:
            raise BevbuildError(
                f"attribute 'grid_size' is {grid!r}, not a positive integer", self.path
            )
        arrays, problems = _open_arrays(self.group, self.path, self.mode)
        if problems:
            raise BevbuildError(problems[0], self.path)
        self._arrays = arrays
        self._names = map_names(self.mode)
        self._maps = [arrays[name] for name in self._names]
        problems = _budget_problems(arrays, self.path)
        if problems:
            raise BevbuildError(problems[0], self.path)
        table = _read(self.path, "embedding_table", arrays["embedding_table"])
        if table.ndim != 2:
            raise BevbuildError(f"array 'embedding_table' is {table.shape}, not (C, D)", self.path)
        problems = _layout_problems(arrays, self.mode, grid, table.shape)
        problems = problems or _chunk_problems(arrays, self.mode)
        if problems:
            raise BevbuildError(problems[0], self.path)
        self.embedding_table: np.ndarray = table

    def __len__(self) -> int:
        return int(self._maps[0].shape[0])

    @property
    def grid_size(self) -> int:
        return int(self.attrs["grid_size"])

    @property
    def resolution_m(self) -> float:
        return float(self.attrs["resolution_m"])

    @property
    def num_classes(self) -> int:
        return int(self.embedding_table.shape[0])

    @property
    def dim(self) -> int:
        return int(self.embedding_table.shape[1])

    def _check(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        return i % len(self)

    def raw_maps(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(present, future) of sample i as stored: (H, W, C) uint16 or (H, W, D) float16."""
        i = self._check(i)
        return tuple(
            _read(self.path, name, arr, i)
            for name, arr in zip(self._names, self._maps, strict=True)
        )

    def counts(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(present, future) (H, W, C) uint16 class counts of sample i."""
        if self.mode != "counts":
            raise BevbuildError("a dense (open-vocabulary) dataset has no class counts", self.path)
        return self.raw_maps(i)

    def embeddings(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(present, future) (H, W, D) float32 cell embeddings, zero where unobserved."""
        if self.mode == "counts":
            p, f = self.counts(i)
            return counts_to_embedding(p, self.embedding_table), counts_to_embedding(
                f, self.embedding_table
            )
        p, f = self.raw_maps(i)
        return np.asarray(p, np.float32), np.asarray(f, np.float32)

    def copies(self) -> np.ndarray:
        """(N,) int16: every sample's augmented copy number (0 = the original)."""
        return _read(self.path, "copy", self._arrays["copy"])

    def sample_info(self, i: int) -> dict[str, Any]:
        i = self._check(i)

        def get(name: str) -> np.ndarray:
            return _read(self.path, name, self._arrays[name], i)

        seq = int(get("sequence_index"))
        sequences = self.attrs.get("sequences") or []
        if not 0 <= seq < len(sequences):
            raise BevbuildError(
                f"sample {i}: sequence_index {seq} outside attribute 'sequences'", self.path
            )
        return {
            "sequence": sequences[seq],
            "sequence_index": seq,
            "frame": int(get("frame")),
            "pose": get("pose"),
            "augmentation": get("augmentation"),
            "copy": int(get("copy")),
        }


def open_dataset(path: str | Path) -> BevStore:
    """Open a dataset; BevbuildError on a missing or foreign store."""
    path = Path(path)
    if not path.exists():
        raise BevbuildError("no such dataset; run `bevbuild accumulate`", path)
    return BevStore(path)


def downsample_sum(maps: np.ndarray, factor: int) -> np.ndarray:
    """(H, W, K) -> (H/f, W/f, K) sums over f x f blocks."""
    if factor == 1:
        return maps
    h, w, k = maps.shape
    return maps.reshape(h // factor, factor, w // factor, factor, k).sum(axis=(1, 3))


# ---- validation ----------------------------------------------------------------------------


def validate_dataset(path: str | Path, max_problems: int = 50, progress: bool = False) -> list[str]:
    """Every problem of a dataset, one line each; empty when valid. Streams by sample.

    Checks the schema (attributes, arrays and their metadata, shapes, dtypes, chunks), the
    embedding table (unit rows, C x D as the attributes say, equal to the taxonomy's where it
    has the same embedding model), the per-sample arrays (sequence index in range, originals
    and every evaluation sample un-augmented, poses rigid), and reads every chunk of each
    sample's maps (`progress`: with a progress bar): a chunk that does not decode is a
    problem of its own, and in the others every cell observed in x is observed in x*, counts
    of x* at least those of x, dense vectors unit or zero.
    """
    path = Path(path)
    problems: list[str] = []

    def bad(what: str) -> bool:
        problems.append(f"{path}: {what}")
        return len(problems) >= max_problems

    def read(name: str, array, index=Ellipsis) -> np.ndarray | None:
        try:
            return _read(path, name, array, index)
        except BevbuildError as exc:
            bad(exc.message.split("; `bevbuild validate`")[0])
            return None

    try:
        group = _open_group(path)
    except BevbuildError as exc:
        return [str(exc)]
    attrs = dict(group.attrs)
    for key, kind in REQUIRED_ATTRS.items():
        if key not in attrs:
            bad(f"missing attribute {key!r}")
        elif not isinstance(attrs[key], kind) or isinstance(attrs[key], bool):
            bad(f"attribute {key!r} has type {type(attrs[key]).__name__}")
    if problems:
        return problems
    mode = attrs["mode"]
    if mode not in MODES:
        return [f"{path}: attribute 'mode' is {mode!r}, not one of {MODES}"]
    grid, dim, names = attrs["grid_size"], attrs["dim"], attrs["class_names"]
    arrays, missing = _open_arrays(group, path, mode)
    for what in missing:
        bad(what)
    if problems:
        return problems

    for what in _budget_problems(arrays, path):
        bad(what)
    if problems:
        return problems
    table = read("embedding_table", arrays["embedding_table"])
    if table is None:
        return problems
    if table.dtype != np.float32 or table.shape != (len(names), dim):
        bad(
            f"embedding_table is {table.dtype} {table.shape}, expected float32 "
            f"({len(names)}, {dim}) from class_names and dim"
        )
        return problems
    norms = np.linalg.norm(table, axis=1)
    if not np.all(np.isfinite(table)) or np.any(np.abs(norms - 1) > 1e-3):
        bad("embedding_table rows are not unit vectors")
    _check_table_against_taxonomy(attrs, table, bad)

    layout = _layout_problems(arrays, mode, grid, table.shape)
    for what in layout:
        bad(what)
    if layout:
        return problems
    p_name, f_name = map_names(mode)
    chunking = _chunk_problems(arrays, mode)
    for what in chunking:
        bad(what)
    if chunking:
        return problems  # (a sample is read by its chunk)
    n = int(arrays[p_name].shape[0])

    per: dict[str, np.ndarray] = {}
    for name in SAMPLE_ARRAYS:
        values = read(name, arrays[name])
        if values is not None:
            per[name] = values
    if len(per) == len(SAMPLE_ARRAYS) and n:
        _check_sample_arrays(attrs, per, bad)
    if len(problems) >= max_problems:
        return problems

    from .progress import bar

    # (a bar in a log file is noise)
    with bar(bool(progress and n and sys.stdout.isatty()), transient=True) as shown:
        task = shown.add_task(f"reading {path.name}", total=n)
        for i in range(n):
            p, f = read(p_name, arrays[p_name], i), read(f_name, arrays[f_name], i)
            shown.advance(task)
            if len(problems) >= max_problems:
                break
            if p is None or f is None:
                continue
            if _check_maps(i, p, f, mode, bad):
                break
    return problems


def _check_maps(i: int, p: np.ndarray, f: np.ndarray, mode: str, bad) -> bool:
    """The content checks of one sample's maps; True when the problem limit is reached."""
    if mode == "counts":
        seen_p, seen_f = p.any(axis=-1), f.any(axis=-1)
        fewer = int(np.any(f < p, axis=-1).sum())
        if fewer and bad(f"sample {i}: x* has fewer points than x in {fewer} cells"):
            return True
    else:
        pn = np.linalg.norm(p.astype(np.float32), axis=-1)
        fn = np.linalg.norm(f.astype(np.float32), axis=-1)
        seen_p, seen_f = pn > 0, fn > 0
        off = (np.abs(pn[seen_p] - 1) > 1e-2).sum() + (np.abs(fn[seen_f] - 1) > 1e-2).sum()
        if not (np.all(np.isfinite(pn)) and np.all(np.isfinite(fn))) or off:
            if bad(f"sample {i}: cell vectors are neither unit nor zero"):
                return True
    lost = int(np.count_nonzero(seen_p & ~seen_f))
    return bool(lost and bad(f"sample {i}: {lost} cells observed in x are unobserved in x*"))


def _check_sample_arrays(attrs: dict, per: dict[str, np.ndarray], bad) -> None:
    seq = per["sequence_index"]
    if np.any((seq < 0) | (seq >= len(attrs["sequences"]))):
        bad(f"sequence_index outside 0..{len(attrs['sequences']) - 1}")
    aug, copy = per["augmentation"], per["copy"]
    identity = np.all(aug == IDENTITY_AUGMENTATION, axis=1)
    if np.any(copy < 0):
        bad("negative copy number")
    if np.any(~identity & (copy == 0)):
        bad(f"{int(np.sum(~identity & (copy == 0)))} original samples (copy 0) are augmented")
    if attrs["split"] != "train" and np.any(~identity):
        bad(f"evaluation split {attrs['split']!r} has augmented samples")
    if not np.all(np.isfinite(aug)) or np.any(aug[:, 3] <= 0):
        bad("augmentation zoom is not positive and finite")
    pose = per["pose"]
    rot = pose[:, :3, :3]
    eye = np.broadcast_to(np.eye(3), rot.shape)
    ok = np.all(np.isfinite(pose)) and np.allclose(rot @ rot.transpose(0, 2, 1), eye, atol=1e-4)
    if not ok or not np.allclose(pose[:, 3], [0, 0, 0, 1], atol=1e-6):
        bad("pose matrices are not rigid transforms")


def _check_table_against_taxonomy(attrs: dict, table: np.ndarray, bad) -> None:
    from .taxonomy import Taxonomy

    try:
        tax = Taxonomy.load(attrs["taxonomy"])
    except BevbuildError:
        return  # a taxonomy this installation does not ship: nothing to compare against
    if tax.embedding_model != attrs["embedding_model"]:
        return
    if tax.names != list(attrs["class_names"]):
        bad(f"class_names differ from taxonomy {tax.name!r}")
    elif tax.embedding_table.shape != table.shape or not np.allclose(
        tax.embedding_table, table, atol=1e-5
    ):
        bad(f"embedding_table differs from the h* of taxonomy {tax.name!r} ({tax.embedding_model})")
