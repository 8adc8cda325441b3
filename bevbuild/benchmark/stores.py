"""The stores of models outside Python (docs/formats.md): the inputs `bevbuild export-inputs`
writes (`bevbuild-inputs/1`) and the predictions `bevbuild benchmark --predictions` scores
(`bevbuild-pred/1`), with the checks `bevbuild validate` runs on each.

bevbuild-inputs/1 (zarr v3 group): attrs format, split, dataset_fingerprint, grid_size,
resolution_m, dim; arrays `present` (S, H, W, D) float16 (x: unit vectors, zero where
unobserved) and `sample_id` (S,) int64 (the sample's index in the dataset).

bevbuild-pred/1 (zarr v3 group): attrs format, name (the method name in results.json), and
optionally identity (an object recorded as the predictor's identity); one group per split
with attrs dataset_fingerprint and arrays `draws` (S, N, H', W', D) float16 (H' = H / f for a
model working f times coarser) and `sample_id` (S,) int64, in any order.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from ..errors import BevbuildError
from ..store_reads import (
    check_chunk_files,
    check_read,
    one_line,
    open_array,
    whole,
    zarr_attributes,
)
from .inputs import SplitReader, evaluation_splits, scored_indices
from .scoring import Method

INPUTS_FORMAT = "bevbuild-inputs/1"
PRED_FORMAT = "bevbuild-pred/1"


def _attrs_format(path: Path) -> str | None:
    try:
        return zarr_attributes(path).get("format")
    except (OSError, ValueError):
        return None


def is_predictions(path: Path) -> bool:
    return Path(path).is_dir() and _attrs_format(Path(path)) == PRED_FORMAT


def is_inputs(path: Path) -> bool:
    return Path(path).is_dir() and _attrs_format(Path(path)) == INPUTS_FORMAT


def validate_inputs(path: Path) -> list[str]:
    """Problems of a `bevbuild-inputs/1` store (what `export-inputs` writes): its attributes
    and arrays against each other (`bevbuild validate`)."""
    import zarr

    path = Path(path)
    try:
        root = zarr.open_group(str(path), mode="r")
        attrs = dict(root.attrs)
        present, ids = root["present"], root["sample_id"]
    except Exception as exc:  # a missing array or unparsable metadata: zarr raises many types
        return [f"{path}: cannot open as {INPUTS_FORMAT}: {type(exc).__name__}: {exc}"[:300]]
    out = []
    for key in ("split", "dataset_fingerprint", "grid_size", "dim"):
        if key not in attrs:
            out.append(f"{path}: attribute {key!r} missing")
    g, d = attrs.get("grid_size"), attrs.get("dim")
    want = (ids.shape[0], g, g, d)
    if present.ndim != 4 or tuple(present.shape) != want:
        out.append(f"{path}: array 'present' is {tuple(present.shape)}, not (S, H, W, D) = {want}")
    if ids.ndim != 1:
        out.append(f"{path}: array 'sample_id' is {tuple(ids.shape)}, not (S,)")
    else:
        try:  # (bounded: its shape is anyone's)
            check_read(ids, "sample_id", tuple(ids.shape), "", path)
            check_chunk_files(ids, path / "sample_id", whole(ids), "sample_id", "", path, False)
            values = np.asarray(ids[...])
        except BevbuildError as exc:
            return [*out, str(exc)]
        except Exception as exc:  # zarr and its codecs raise many types for a damaged chunk
            return [*out, f"{path}: array 'sample_id': unreadable chunk ({one_line(exc)})"]
        if len(np.unique(values)) != len(values) or (values < 0).any():
            out.append(f"{path}: array 'sample_id' holds repeated or negative ids")
    return out


def export_inputs(
    ws, recipe, split: str, out: Path, progress: bool = True, force: bool = False
) -> Path:
    """Write the x maps of `split` (the samples the benchmark scores) to `out`, atomically;
    an existing `out` is refused unless `force` (then replaced once the new one is whole)."""
    import zarr

    from ..atomic import atomic_dir

    out = Path(out)
    if (out.exists() or out.is_symlink()) and not force:
        raise BevbuildError("already exists; give another path, or --force to replace it", out)
    if force and (out.exists() or out.is_symlink()) and not is_inputs(out):
        # --force replaces only what export-inputs wrote: never a dataset, a file, a folder
        what = "not a zarr store"
        if out.is_dir() and not out.is_symlink() and (out / "zarr.json").is_file():
            what = f"a zarr store but not a {INPUTS_FORMAT} store ({_attrs_format(out)!r})"
        elif out.is_symlink() or not out.is_dir():
            what = "not a zarr store (a file or a link)"
        raise BevbuildError(f"exists and is {what}; not replaced, give another path", out)
    names = evaluation_splits(recipe)
    if split not in names:
        train = split == "train" and split in recipe.splits  # scored only when asked for
        raise BevbuildError(
            f"split {split!r} is not an evaluation split of the recipe ({', '.join(names)});"
            + (
                " set `[benchmark] train_samples` in the recipe to score training samples"
                if train
                else " benchmark scores only those"
            )
        )
    path = ws.dataset(split)
    if not path.exists():
        raise BevbuildError(f"no dataset for split {split!r}; run `bevbuild accumulate`", path)
    reader = SplitReader(path)
    ids = scored_indices(split, reader, recipe)
    g_, d = reader.grid_size, reader.dim
    try:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BevbuildError(f"cannot write here ({exc.strerror})", out) from None
    if not os.access(Path(out).parent, os.W_OK):
        raise BevbuildError("cannot write here (its folder is not writable)", out)
    with atomic_dir(out) as tmp:
        root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        root.attrs.update(
            {
                "format": INPUTS_FORMAT,
                "split": split,
                "dataset_fingerprint": reader.content_hash,
                "grid_size": g_,
                "resolution_m": float(reader.attrs.get("resolution_m", 0.0)),
                "dim": d,
            }
        )
        present = root.create_array(
            "present",
            shape=(len(ids), g_, g_, d),
            chunks=(1, g_, g_, d),
            dtype="float16",
            dimension_names=("sample", "row", "col", "dim"),
            attributes={"description": "x: unit cell embeddings, zero where unobserved"},
        )
        root.create_array(
            "sample_id",
            shape=(len(ids),),
            dtype="int64",
            dimension_names=("sample",),
            attributes={"description": "the sample's index in the split's dataset"},
        )[...] = np.asarray(ids, np.int64)
        from ..progress import bar as progress_bar

        with progress_bar(progress, transient=True) as bar:
            task = bar.add_task(f"export-inputs {split}", total=len(ids))
            for row, i in enumerate(ids):
                x = reader.sample(i, [1], "cpu")[0][0]
                present[row] = x.permute(1, 2, 0).numpy().astype(np.float16)
                bar.advance(task)
    return Path(out)


class StoredPredictions:
    """A `bevbuild-pred/1` store, checked against the workspace's datasets.

    Anyone writes these, so every read is bounded (`bevbuild.store_reads`): the metadata of
    `draws` and `sample_id` is checked against the dataset and the read budget before a chunk
    is decoded, each chunk file before it is read, and every chunk must be there; draws that
    are not finite are an error, never scored.
    """

    def __init__(self, path: str | Path, reserved: dict[str, str] | None = None):
        """`reserved`: the names a store may not take, each with whose it is (a baseline's,
        the workspace model's: its column and its report would be replaced)."""
        import zarr

        reserved = reserved or {}
        self.path = Path(path)
        if not is_predictions(self.path):
            raise BevbuildError(f"not a {PRED_FORMAT} store (zarr.json format attribute)", path)
        try:
            self.root = zarr.open_group(str(self.path), mode="r")
        except Exception as exc:  # zarr raises several types for a broken store
            raise BevbuildError(f"cannot open zarr group: {one_line(exc)}", self.path) from None
        self.attrs = dict(self.root.attrs)
        self.name = str(self.attrs.get("name") or self.path.stem)
        if self.name in reserved:
            raise BevbuildError(
                f"the store's name {self.name!r} is {reserved[self.name]} (its column in"
                " results.json and its report); give the store another `name` attribute",
                self.path,
            )

    def splits(self) -> list[str]:
        try:
            return sorted(name for name, _ in self.root.groups())
        except Exception as exc:  # a member whose zarr.json zarr cannot read
            raise BevbuildError(f"unreadable split group ({one_line(exc)})", self.path) from None

    def scored_splits(self, splits: dict) -> dict:
        """The evaluation splits of `splits` (name -> dataset) this store holds draws for: it
        may hold some of them (a model run on one split); a group for a split that is not an
        evaluation split of the recipe is an error."""
        held = self.splits()
        other = [s for s in held if s not in splits]
        if other:
            raise BevbuildError(
                f"split {other[0]!r} is not an evaluation split of the recipe"
                f" ({', '.join(splits)})",
                self.path,
            )
        if not held:
            raise BevbuildError("no split group", self.path)
        return {s: path for s, path in splits.items() if s in held}

    def _arrays(self, split: str):
        """(draws, sample_id) of a split, their metadata read (one line when it cannot be)."""
        where = f"split {split!r}"
        try:
            group = self.root[split]
        except Exception as exc:  # zarr raises many types for a damaged group
            raise BevbuildError(f"{where}: unreadable group ({one_line(exc)})", self.path) from None
        return tuple(
            open_array(group, name, self.path / split / name, where, self.path)
            for name in ("draws", "sample_id")
        )

    def problems(
        self, split: str, reader: SplitReader, indices: list[int], every_draw: bool = False
    ) -> list[str]:
        """Every problem of one split's predictions against its dataset, one line each
        (`every_draw`: also read every draw, as `validate` does, for damaged, missing or
        non-finite chunks)."""
        where = f"{self.path}: split {split!r}"
        if split not in self.splits():
            return [f"{where}: no group for this split"]
        try:
            draws, ids = self._arrays(split)
        except BevbuildError as exc:
            return [str(exc)]
        out = []
        if getattr(draws.dtype, "kind", "") != "f":
            out.append(f"{where}: draws are {draws.dtype}, expected float16")
        if len(draws.shape) != 5:
            return [*out, f"{where}: draws has shape {draws.shape}, expected (S, N, H, W, D)"]
        s, n, h, w, d = draws.shape
        if d != reader.dim:
            out.append(f"{where}: draws have D = {d}, the dataset's embeddings {reader.dim}")
        if h != w or h < 1 or reader.grid_size % h:
            out.append(
                f"{where}: draws are {h}x{w} cells, expected the dataset's {reader.grid_size}"
                f"x{reader.grid_size} or a grid that divides it"
            )
        if n < 1:
            out.append(f"{where}: draws hold no draw (N = 0)")
        if s > len(reader):
            out.append(f"{where}: draws hold {s} samples, more than the dataset's {len(reader)}")
        if len(ids.shape) != 1 or ids.shape[0] != s:
            out.append(f"{where}: sample_id has shape {ids.shape}, expected ({s},)")
        elif getattr(ids.dtype, "kind", "") not in "iu":
            out.append(f"{where}: sample_id is {ids.dtype}, expected int64")
        if out:
            return out
        try:  # what a read decodes, from the metadata alone
            check_read(draws, "draws", (1, n, h, w, d), f"split {split!r}", self.path)
            check_read(ids, "sample_id", (s,), f"split {split!r}", self.path)
            got = self._sample_ids(split, ids).tolist()
        except BevbuildError as exc:
            return [str(exc)]
        if len(set(got)) != len(got):
            out.append(f"{where}: sample_id has duplicates")
        elif set(got) != set(indices):
            missing = sorted(set(indices) - set(got))[:5]
            extra = sorted(set(got) - set(indices))[:5]
            out.append(
                f"{where}: sample ids are not the benchmark's {len(indices)} samples"
                f" (missing {missing}, unexpected {extra}); write the ids"
                " `bevbuild export-inputs` gives"
            )
        fp = self.root[split].attrs.get("dataset_fingerprint")
        if fp != reader.content_hash:
            out.append(
                f"{where}: dataset_fingerprint {fp!r} is not the dataset's"
                f" {reader.content_hash!r} (predictions for another build of the split)"
            )
        if every_draw and not out:
            for row, index in enumerate(got):
                try:
                    self._read_draws(split, draws, row, index, 0, n)
                except BevbuildError as exc:
                    out.append(str(exc))
                    if len(out) >= 20:
                        break
        return out

    def _sample_ids(self, split: str, ids) -> np.ndarray:
        where = f"split {split!r}"
        # (not required: zarr skips a chunk of fill values, ids 0 of a one-sample chunk)
        check_chunk_files(ids, self.path / split / "sample_id", whole(ids), "sample_id", where,
                          self.path, required=False)  # fmt: skip
        try:
            return np.asarray(ids[...])
        except Exception as exc:  # zarr and its codecs raise many types for a damaged chunk
            raise BevbuildError(
                f"{where}: array 'sample_id': unreadable chunk ({one_line(exc)})", self.path
            ) from None

    def _read_draws(self, split: str, draws, row: int, index: int, start: int, k: int):
        """Draws start..start+k of the store's row `row` (dataset sample `index`) as float32
        (k, H, W, D): every chunk there, decodable and finite, else one line."""
        where = f"split {split!r}"
        _, _, h, w, d = draws.shape
        block = ((row, row + 1), (start, start + k), (0, h), (0, w), (0, d))
        check_chunk_files(draws, self.path / split / "draws", block, "draws", where, self.path,
                          required=True)  # fmt: skip
        try:
            values = np.asarray(draws[row, start : start + k], np.float32)
        except Exception as exc:  # zarr and its codecs raise many types for a damaged chunk
            raise BevbuildError(
                f"{where}: array 'draws' sample {index}: unreadable chunk ({one_line(exc)})",
                self.path,
            ) from None
        bad = values.size - int(np.count_nonzero(np.isfinite(values)))
        if bad:
            raise BevbuildError(
                f"{where}: sample {index}: {bad} draw values are not finite (NaN or inf);"
                " a draw is unit vectors, zero where unobserved",
                self.path,
            )
        return values

    def method(self, split: str, samples: int, grid_size: int):
        """The split's draws as a `scoring.Method` of the store's name; draws coarser than
        the dataset's `grid_size` are scored as a predictor's with that `downsample`. Call
        after `problems` found none: it checks what is read here."""
        draws, ids = self._arrays(split)
        row = {int(i): r for r, i in enumerate(self._sample_ids(split, ids).tolist())}
        n = int(draws.shape[1])
        if n != 1 and n < samples:
            raise BevbuildError(
                f"split {split!r} holds {n} draws per sample; score it with --samples {n}"
                " or fewer, or store more draws",
                self.path,
            )

        def draw(index, _x, start, k):
            block = self._read_draws(split, draws, row[index], index, start, k)  # (k,H,W,D)
            return torch.from_numpy(block).permute(0, 3, 1, 2)[None]

        f = grid_size // int(draws.shape[2])
        return Method(self.name, draw, downsample=f, deterministic=n == 1)
