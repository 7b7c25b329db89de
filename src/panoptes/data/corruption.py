"""Counting the corrupt data the readers skip (``data.skip_corrupt``): one counter for all of them.

The image windows count the errors the shard reader attaches to its chunks; the feature cache counts
them while it builds and stores one record per unusable step in ``episode.json``; the feature windows
count those records again when they train. All three count through ``CorruptionCounts``, so a corrupt
sample, a corrupt shard and the steps lost to it are counted the same way wherever they are met.

Each unusable step has a kind: ``"sample"`` (that sample does not parse or decode), ``"shard"`` (the
first step a truncated, short or out-of-order shard lost) or ``"lost"`` (a later step lost to the same
shard), so a shard counts once however many steps it took with it. The first few errors are kept, with
their file and key, as examples for the log.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Self

from panoptes.data.reader import CorruptShardError

MAX_EXAMPLES = 10


def corruption_kind(index: int, error: Exception) -> str:
    """``"shard"``, ``"lost"`` or ``"sample"`` for the reader's error at step ``index``."""
    if isinstance(error, CorruptShardError):
        return "shard" if index == error.first_missing else "lost"
    return "sample"


@dataclass(kw_only=True)
class CorruptionCounts:
    """The corrupt data one reader met (counts add up over readers with ``total``)."""

    corrupt_samples: int = 0
    corrupt_shards: int = 0  # truncated, short or out-of-order shards
    missing_steps: int = 0  # steps lost to those shards
    examples: list[str] = field(default_factory=list)  # the first few errors, with file and key

    @property
    def corrupt(self) -> bool:
        return bool(self.corrupt_samples or self.corrupt_shards)

    def note(self, error: Exception | str) -> None:
        if len(self.examples) < MAX_EXAMPLES:
            self.examples.append(str(error))

    def count(self, index: int, error: Exception) -> dict[str, Any]:
        """Count the unusable step ``index``; returns its record (index, kind, message) for ``recount``."""
        record = {"index": index, "kind": corruption_kind(index, error), "message": str(error)}
        self.recount(record)
        return record

    def recount(self, record: Mapping[str, Any]) -> None:
        """Count a step from its record, as the feature cache stores it."""
        kind = record["kind"]
        self.missing_steps += kind in ("shard", "lost")
        self.corrupt_shards += kind == "shard"
        self.corrupt_samples += kind == "sample"
        if kind != "lost":
            self.note(record["message"])

    @classmethod
    def total(cls, parts: Iterable[dict[str, Any]]) -> Self:
        """The sum of counts given as dicts (``asdict`` of one each); examples up to the limit."""
        out = cls()
        for p in parts:
            for k, v in p.items():
                if k == "examples":
                    out.examples.extend(v[: MAX_EXAMPLES - len(out.examples)])
                elif hasattr(out, k):
                    setattr(out, k, getattr(out, k) + v)
        return out
