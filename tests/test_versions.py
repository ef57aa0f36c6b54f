"""Version vectors (protocol.versions): the range form answers every question as the plain
set of sequence numbers per robot does, on seeded random histories with gaps, repeats,
out-of-order arrivals and wire versions whose ranges overlap or come unsorted."""

from __future__ import annotations

import random

import pytest

from protocol.versions import Version, ranges_problem


def ranges_of(seqs: set[int]) -> list[tuple[int, int]]:
    """The reference's wire form: sorted disjoint inclusive ranges covering exactly ``seqs``."""
    out: list[tuple[int, int]] = []
    for s in sorted(seqs):
        if out and s == out[-1][1] + 1:
            out[-1] = (out[-1][0], s)
        else:
            out.append((s, s))
    return out


class SetVersion:
    """The reference: per robot, the set of sequence numbers."""

    def __init__(self) -> None:
        self.seqs: dict[str, set[int]] = {}

    def add(self, r: str, s: int) -> None:
        self.seqs.setdefault(r, set()).add(s)

    def wire(self) -> dict[str, list[tuple[int, int]]]:
        return {r: ranges_of(s) for r, s in sorted(self.seqs.items()) if s}


def _history(rng: random.Random, robots: int, n: int) -> list[tuple[str, int]]:
    """Mostly in order per robot, with gaps later filled, repeats and stray late ones."""
    out = []
    for _ in range(n):
        r = f"r{rng.randrange(robots)}"
        s = rng.choice([rng.randint(1, 60), rng.randint(1, 8), rng.randint(40, 60)])
        out.append((r, s))
    return out


def _wire(rng: random.Random, robots: int) -> dict[str, list[tuple[int, int]]]:
    """A wire version as a peer may send it: unsorted, overlapping or adjacent ranges."""
    out = {}
    for k in range(robots + 1):  # one robot this side may not know
        ranges = []
        for _ in range(rng.randint(0, 4)):
            lo = rng.randint(1, 60)
            ranges.append((lo, lo + rng.randint(0, 12)))
        rng.shuffle(ranges)
        out[f"r{k}"] = ranges
    return out


@pytest.mark.parametrize("seed", range(40))
def test_the_range_form_answers_as_the_set_of_numbers(seed):
    rng = random.Random(seed)
    v, ref = Version(), SetVersion()
    for r, s in _history(rng, 4, rng.randint(0, 200)):
        v.add(r, s)
        ref.add(r, s)
        assert v.has(r, s)
    assert v.count() == sum(len(s) for s in ref.seqs.values())
    assert v.to_wire() == ref.wire()
    for k in range(5):
        r = f"r{k}"
        mine = ref.seqs.get(r, set())
        assert v.last(r) == max(mine, default=0)
        assert list(v.seqs_of(r)) == sorted(mine)
        assert all(v.has(r, s) == (s in mine) for s in range(0, 75))
    for _ in range(5):
        other = _wire(rng, 4)
        theirs = {r: {s for lo, hi in rs for s in range(lo, hi + 1)} for r, rs in other.items()}
        expected = [(r, s) for r in sorted(ref.seqs) for s in sorted(ref.seqs[r])
                    if s not in theirs.get(r, set())]
        assert v.missing_from(other) == expected
        assert v.covers(other) == all(s in ref.seqs.get(r, set())
                                      for r, ss in theirs.items() for s in ss)
        back = Version.from_wire(other)
        assert back.count() == sum(len(ss) for ss in theirs.values())
        assert back.to_wire() == {r: ranges_of(ss) for r, ss in sorted(theirs.items()) if ss}
        assert back.covers(other) and Version.from_wire(v.to_wire()).to_wire() == v.to_wire()


def test_a_version_covers_itself_and_an_empty_one_and_not_more():
    v = Version()
    for s in (1, 2, 3, 7):
        v.add("r1", s)
    assert v.covers(v.to_wire()) and v.covers({}) and v.covers({"r2": []})
    assert not v.covers({"r1": [(3, 7)]}) and not v.covers({"r2": [(1, 1)]})
    assert v.covers({"r1": [(5, 4)]})  # an empty range holds nothing to lack
    assert v.missing_from({"r1": [(2, 2)], "r9": [(1, 5)]}) == [("r1", 1), ("r1", 3), ("r1", 7)]


@pytest.mark.parametrize(("ranges", "problem"), [
    ([], ""), ([(3, 4), (1, 1)], ""), ([(1, 2), (3, 3)], ""),
    ([(1, 3), (3, 5)], "ranges overlap"), ([(5, 9), (1, 6)], "ranges overlap"),
    ([(0, 2)], "range [0, 2] is not 1 <= lo <= hi"), ([(4, 3)], "range [4, 3] is not 1 <= lo <= hi"),
])
def test_a_version_from_the_wire_is_checked_range_by_range(ranges, problem):
    assert ranges_problem(ranges) == problem
