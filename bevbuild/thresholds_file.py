"""Reading `thresholds.json` (written by `bevbuild fit-thresholds`): one reader with a schema,
used by `benchmark`, `show -q` and `taxonomy query`.

Every τ must be a finite number in [-1, 1] (JSON `NaN`, a string or a missing τ is a one-line
error naming the file and the key), `queries` an object of objects, `skipped` an object of
reasons. Other keys (w, b, fit quality, counts) are kept as they are.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .errors import BevbuildError, validation_error
from .hashing import short_hash

Tau = Annotated[float, Field(strict=True, ge=-1.0, le=1.0, allow_inf_nan=False)]


class QueryThreshold(BaseModel):
    model_config = ConfigDict(extra="allow")
    tau: Tau  # the decision boundary -b/w of the query's logistic fit


class Thresholds(BaseModel):
    model_config = ConfigDict(extra="allow")
    queries: dict[str, QueryThreshold]  # query term -> its fit
    embedding_model: str | None = None  # the embedding model the cells were embedded with
    skipped: dict[str, str] = {}  # queries that could not be fit -> why
    observed_cells: dict[str, dict] = {}  # query -> observed member / non-member cell counts

    def tau(self, query: str) -> float | None:
        """τ of a query, matched as a taxonomy term (case and spacing ignored); None if unfit."""
        from .taxonomy import normalise_term

        for key, entry in self.queries.items():
            if normalise_term(key) == normalise_term(query):
                return float(entry.tau)
        return None


def read_thresholds(path: str | Path) -> Thresholds:
    """The thresholds at `path`, checked; BevbuildError (one line) when missing or invalid."""
    path = Path(path)
    if not path.is_file():
        raise BevbuildError("no thresholds; run `bevbuild fit-thresholds`", path)
    try:
        data = json.loads(path.read_text())
    except (ValueError, OSError) as exc:
        msg = str(exc).splitlines()[0]
        raise BevbuildError(
            f"corrupt thresholds ({msg}); rerun `bevbuild fit-thresholds`", path
        ) from None
    try:
        return Thresholds.model_validate(data)
    except ValidationError as exc:
        raise validation_error(
            exc,
            path,
            missing="is missing",
            document="not a JSON object of thresholds",
            hint="; rerun `bevbuild fit-thresholds`",
        ) from None


def thresholds_hash(path: str | Path) -> str:
    """A short sha256 of the file's bytes, as results.json records it."""
    return short_hash(Path(path).read_bytes())
