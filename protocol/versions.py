"""Version vectors over delta identities ``(robot_id, seq)``: which deltas a map holds.

A map is the sum of the deltas it applied, so the set of their identities is its version,
whatever node applied them and in whatever order. On the wire a version is, per robot, the
sorted disjoint inclusive ranges of its sequence numbers, ``{"r1": [[1, 12], [14, 14]]}``:
usually one range per robot (a robot's deltas arrive mostly in order), a gap where a node has
not yet received a delta that another node applied first.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable
from typing import Annotated

from pydantic import Field, Strict

from protocol.limits import MAX_LIST, MAX_SEQ

_Seq = Annotated[int, Field(ge=1, le=MAX_SEQ)]
_RobotId = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
_Range = Annotated[tuple[_Seq, _Seq], Strict(False)]
"""A JSON array of two seqs: lax only in taking a list for the tuple (the node validates JSON
it parsed already, where a range is a list); its numbers stay strict."""
WireVersion = dict[_RobotId, Annotated[list[_Range], Field(max_length=MAX_LIST)]]
"""Robot id -> ranges; every number a sequence number (1 <= seq < 2^53), bounded lists."""


def ranges_of(seqs: Iterable[int]) -> list[tuple[int, int]]:
    """Sorted disjoint inclusive ranges covering exactly ``seqs``."""
    out: list[tuple[int, int]] = []
    for s in sorted(set(seqs)):
        if out and s == out[-1][1] + 1:
            out[-1] = (out[-1][0], s)
        else:
            out.append((s, s))
    return out


class Ranges:
    """A read-only set of sequence numbers given as ranges; membership in O(log ranges)."""

    def __init__(self, ranges: Iterable[tuple[int, int]] = ()) -> None:
        self._ranges = sorted((int(lo), int(hi)) for lo, hi in ranges)
        self._los = [lo for lo, _ in self._ranges]

    def __contains__(self, seq: int) -> bool:
        k = bisect.bisect_right(self._los, seq) - 1
        return k >= 0 and self._ranges[k][0] <= seq <= self._ranges[k][1]

    def check(self) -> str:
        """Empty if the ranges are well formed (positive, ordered, disjoint); else why not."""
        last = 0
        for lo, hi in self._ranges:
            if lo < 1 or hi < lo:
                return f"range [{lo}, {hi}] is not 1 <= lo <= hi"
            if lo <= last:
                return "ranges overlap"
            last = hi
        return ""


class Version:
    """A mutable version vector: per robot, the sequence numbers applied."""

    def __init__(self) -> None:
        self.seqs: dict[str, set[int]] = {}

    def add(self, robot_id: str, seq: int) -> None:
        self.seqs.setdefault(robot_id, set()).add(seq)

    def has(self, robot_id: str, seq: int) -> bool:
        return seq in self.seqs.get(robot_id, ())

    def count(self) -> int:
        return sum(len(s) for s in self.seqs.values())

    def last(self, robot_id: str) -> int:
        """The highest sequence number of ``robot_id`` applied (0: none)."""
        return max(self.seqs.get(robot_id, ()), default=0)

    def to_wire(self) -> WireVersion:
        return {r: ranges_of(s) for r, s in sorted(self.seqs.items())}

    @staticmethod
    def from_wire(wire: WireVersion) -> Version:
        v = Version()
        for r, ranges in wire.items():
            v.seqs[r] = {s for lo, hi in ranges for s in range(lo, hi + 1)}
        return v

    def missing_from(self, other: WireVersion) -> list[tuple[str, int]]:
        """The identities this version holds that ``other`` lacks, robot by robot, in order."""
        out: list[tuple[str, int]] = []
        for r in sorted(self.seqs):
            theirs = Ranges(other.get(r, ()))
            out.extend((r, s) for s in sorted(self.seqs[r]) if s not in theirs)
        return out
