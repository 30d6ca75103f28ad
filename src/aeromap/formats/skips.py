"""What a parser skipped, and why."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field


@dataclass
class SkipCounts:
    """Counts of skipped items by reason, plus the garbage bytes stepped over.

    Reasons are short snake_case words (``bad_checksum``, ``truncated``,
    ``garbage``, ``unknown_descriptor`` ...). ``garbage_bytes`` counts bytes
    that belonged to no recognised record.
    """

    counts: Counter = field(default_factory=Counter)
    garbage_bytes: int = 0

    def add(self, reason: str, n: int = 1) -> None:
        if n:
            self.counts[reason] += int(n)

    def merge(self, other: "SkipCounts") -> "SkipCounts":
        self.counts.update(other.counts)
        self.garbage_bytes += other.garbage_bytes
        return self

    @property
    def total(self) -> int:
        return int(sum(self.counts.values()))

    def as_dict(self) -> dict:
        out = {k: int(v) for k, v in sorted(self.counts.items()) if v}
        if self.garbage_bytes:
            out["garbage_bytes"] = int(self.garbage_bytes)
        return out
