"""Version vectors over delta identities ``(robot_id, seq)``: which deltas a map holds.

A map is the sum of the deltas it applied, so the set of their identities is its version,
whatever node applied them and in whatever order. On the wire a version is, per robot, the
sorted disjoint inclusive ranges of its sequence numbers, ``{"r1": [[1, 12], [14, 14]]}``:
usually one range per robot (a robot's deltas arrive mostly in order), a gap where a node has
not yet received a delta that another node applied first.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable, Iterator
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


def ranges_problem(ranges: Iterable[tuple[int, int]]) -> str:
    """Empty if ``ranges`` are well formed (each 1 <= lo <= hi, none overlapping, in any
    order); else why not."""
    last = 0
    for lo, hi in sorted(ranges):
        if lo < 1 or hi < lo:
            return f"range [{lo}, {hi}] is not 1 <= lo <= hi"
        if lo <= last:
            return "ranges overlap"
        last = hi
    return ""


def _last_from(rs: list[list[int]], seq: int) -> int:
    """The index of the last of the sorted ranges ``rs`` that starts at or before ``seq``
    (-1: none)."""
    return bisect.bisect_right(rs, [seq, MAX_SEQ + 1]) - 1


def _merged(ranges: Iterable[tuple[int, int]]) -> list[list[int]]:
    """``ranges`` sorted, with overlapping and adjacent ones joined: ``[[lo, hi], ...]``."""
    out: list[list[int]] = []
    for lo, hi in sorted((int(lo), int(hi)) for lo, hi in ranges):
        if out and lo <= out[-1][1] + 1:
            out[-1][1] = max(out[-1][1], hi)
        else:
            out.append([lo, hi])
    return out


class Version:
    """A mutable version vector: per robot, the sequence numbers applied, kept as sorted
    disjoint ranges (joined where adjacent), as on the wire.

    Why ranges, not a set of numbers: a robot's deltas arrive mostly in order, so a robot is
    one range or a few, and what an exchange and each round of anti-entropy ask of a version
    (its wire form, what another lacks, whether it holds another) costs a few steps per robot
    and per missing delta, not a step per delta applied since the mission began."""

    def __init__(self) -> None:
        self._ranges: dict[str, list[list[int]]] = {}
        self._count = 0

    def add(self, robot_id: str, seq: int) -> None:
        rs = self._ranges.setdefault(robot_id, [])
        k = _last_from(rs, seq)
        if k >= 0 and seq <= rs[k][1]:
            return  # held already
        self._count += 1
        joins_left = k >= 0 and rs[k][1] == seq - 1
        joins_right = k + 1 < len(rs) and rs[k + 1][0] == seq + 1
        if joins_left and joins_right:
            rs[k][1] = rs[k + 1][1]
            del rs[k + 1]
        elif joins_left:
            rs[k][1] = seq
        elif joins_right:
            rs[k + 1][0] = seq
        else:
            rs.insert(k + 1, [seq, seq])

    def has(self, robot_id: str, seq: int) -> bool:
        rs = self._ranges.get(robot_id, [])
        k = _last_from(rs, seq)
        return k >= 0 and seq <= rs[k][1]

    def count(self) -> int:
        return self._count

    def last(self, robot_id: str) -> int:
        """The highest sequence number of ``robot_id`` applied (0: none)."""
        rs = self._ranges.get(robot_id)
        return rs[-1][1] if rs else 0

    def seqs_of(self, robot_id: str) -> Iterator[int]:
        """The sequence numbers of ``robot_id`` applied, in order."""
        for lo, hi in self._ranges.get(robot_id, ()):
            yield from range(lo, hi + 1)

    def to_wire(self) -> WireVersion:
        return {r: [(lo, hi) for lo, hi in rs] for r, rs in sorted(self._ranges.items()) if rs}

    @staticmethod
    def from_wire(wire: WireVersion) -> Version:
        v = Version()
        for r, ranges in wire.items():
            rs = _merged(ranges)
            if rs:
                v._ranges[r] = rs
                v._count += sum(hi - lo + 1 for lo, hi in rs)
        return v

    def covers(self, other: WireVersion) -> bool:
        """Whether this version holds every identity ``other`` holds."""
        for r, ranges in other.items():
            rs = self._ranges.get(r, [])
            for lo, hi in ranges:
                if lo > hi:
                    continue  # holds nothing
                k = _last_from(rs, lo)
                if k < 0 or hi > rs[k][1]:  # ours are joined: one of them holds it all, or none
                    return False
        return True

    def missing_from(self, other: WireVersion) -> list[tuple[str, int]]:
        """The identities this version holds that ``other`` lacks, robot by robot, in order."""
        out: list[tuple[str, int]] = []
        for r in sorted(self._ranges):
            got = other.get(r, ())
            ours = self._ranges[r]
            if len(got) == 1 and len(ours) == 1 and got[0][0] <= ours[0][0] \
                    and ours[0][1] <= got[0][1]:
                continue  # the usual case: they hold all of it
            theirs = _merged(got)
            t = 0
            for lo, hi in ours:
                s = lo
                while s <= hi:
                    while t < len(theirs) and theirs[t][1] < s:
                        t += 1
                    if t < len(theirs) and theirs[t][0] <= s:  # theirs holds s..: skip it
                        s = theirs[t][1] + 1
                        continue
                    end = hi if t == len(theirs) else min(hi, theirs[t][0] - 1)
                    out.extend((r, x) for x in range(s, end + 1))
                    s = end + 1
        return out
