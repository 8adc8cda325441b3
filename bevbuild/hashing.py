"""Short hashes: the first 16 hex digits of a SHA-256, as stamps, attributes and reports record
them (recipe sections, terms, thresholds files, models, datasets, accumulate jobs)."""

from __future__ import annotations

import hashlib

SHORT_HEX = 16  # 64 bits: identities of a workspace's things, not a security boundary


def short(h) -> str:
    """The short form of a running hashlib hash (fed piece by piece by the caller)."""
    return h.hexdigest()[:SHORT_HEX]


def short_hash(data: bytes | str) -> str:
    """The short SHA-256 of `data` (a str is hashed as UTF-8)."""
    return short(hashlib.sha256(data.encode() if isinstance(data, str) else data))
