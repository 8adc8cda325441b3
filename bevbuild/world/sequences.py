"""Which sequences generate-world builds: the recipe's, the named ones of them, or given specs."""

from __future__ import annotations

from collections.abc import Sequence

from ..errors import BevbuildError
from ..recipe import Recipe, SequenceSpec


def default_sequences(recipe: Recipe) -> list[SequenceSpec]:
    return list(recipe.world.sequences) or [SequenceSpec(name="town-000", seed=recipe.seed)]


def resolve_sequences(
    recipe: Recipe, sequences: Sequence[SequenceSpec | str] | None
) -> list[SequenceSpec]:
    """The specs to build: the recipe's, the named ones of them, or the given specs."""
    known = {s.name: s for s in default_sequences(recipe)}
    if sequences is None:
        specs = list(known.values())
    else:
        specs = []
        for s in sequences:
            if isinstance(s, SequenceSpec):
                specs.append(s)
            elif s in known:
                specs.append(known[s])
            else:
                raise BevbuildError(
                    f"no sequence {s!r} in the recipe (it has: {', '.join(known) or 'none'})",
                    recipe.source,
                )
    names = [s.name for s in specs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise BevbuildError(f"sequence names must be unique: {', '.join(dup)}", recipe.source)
    return specs
