"""The conventional paths of a workspace, so stages chain with no other arguments."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .errors import BevbuildError

# what generate-world writes beside the logs, by name
RESERVED_LOG_NAMES = {"recipe.toml": "the resolved recipe the stage writes"}


# bytes of a sequence, split, model or report name: a file system takes 255 a folder name,
# and the stages' hidden siblings (`.<name>.tmp-<pid>-<8 hex>`) need up to 40 more
MAX_NAME_BYTES = 200


def _check_length(kind: str, name: str, folder: Path) -> None:
    size = len(name.encode("utf-8", "surrogateescape"))
    if size > MAX_NAME_BYTES:
        raise BevbuildError(
            f"the {kind} name {name[:24]!r}... is {size} bytes, more than the {MAX_NAME_BYTES}"
            " a name may have (a folder name and its temporary siblings must fit the file"
            " system's 255)",
            folder,
        )


def portable(path: str | Path) -> str:
    """A path as an output records it, free of where the workspace lies (`bev/train.zarr`):
    the same recipe gives the same bytes, and the same content hashes, in any workspace."""
    return "/".join(Path(path).parts[-2:])


@dataclass(frozen=True)
class Workspace:
    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    def log(self, sequence: str) -> Path:
        """logs/<sequence>; a name of what the stages keep beside the logs is refused."""
        _check_length("sequence", sequence, self.logs)
        if sequence in RESERVED_LOG_NAMES:
            raise BevbuildError(
                f"a sequence may not be named {sequence!r}: logs/{sequence} is"
                f" {RESERVED_LOG_NAMES[sequence]}; rename the sequence",
                self.logs,
            )
        return self.logs / sequence

    @property
    def bev(self) -> Path:
        return self.root / "bev"

    def dataset(self, split: str) -> Path:
        _check_length("split", split, self.bev)
        return self.bev / f"{split}.zarr"

    @property
    def odometry(self) -> Path:
        return self.bev / "odometry.json"

    @property
    def thresholds(self) -> Path:
        return self.root / "thresholds.json"

    def model(self, name: str) -> Path:
        _check_length("model", name, self.root / "models")
        return self.root / "models" / name

    def report(self, name: str) -> Path:
        _check_length("report", name, self.root / "reports")
        return self.root / "reports" / name

    @property
    def figures(self) -> Path:
        return self.root / "figures"

    def sequences(self) -> list[str]:
        """Sequences present under logs/ (complete ones: they have meta.json)."""
        if not self.logs.is_dir():
            return []
        return sorted(p.name for p in self.logs.iterdir() if (p / "meta.json").is_file())
